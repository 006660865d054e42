"""Where the host keeps its state between commands: each rig's confirmed zero and last pose
(:mod:`hil.homing`) and, by default, the patient record's database and file store
(:mod:`ankle_ocp.app.record`)."""
from __future__ import annotations

import os
from pathlib import Path

STATE_DIR_ENV = "ANKLE_OCP_STATE_DIR"


def state_dir() -> Path:
    """$ANKLE_OCP_STATE_DIR, else $XDG_STATE_HOME/ankle-ocp, else ~/.local/state/ankle-ocp."""
    if os.environ.get(STATE_DIR_ENV):
        return Path(os.environ[STATE_DIR_ENV])
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "ankle-ocp"
