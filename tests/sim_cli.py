"""``python -m tests.sim_cli ARGS``: the ``ankle-ocp`` command with ``--rig sim`` on a simulated clock,
for tests that must run it in another process (a real full disk in its own mount namespace)."""
from __future__ import annotations

import sys

from ankle_ocp.app.cli import main
from hil import rig as rigs
from tests.helpers import fast_sim_factory

if __name__ == "__main__":
    rigs.open_rig = fast_sim_factory([], [])
    sys.exit(main(sys.argv[1:]))
