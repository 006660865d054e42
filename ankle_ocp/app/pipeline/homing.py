"""Homing: the operator confirms neutral with the foot strapped and the encoders are zeroed there
(:func:`home`, the only stage that zeros; every motion checks that zero first)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ankle_ocp.app.pipeline.common import QUIET, Controls, RigSpec
from ankle_ocp.errors import BadInput
from hil.homing import HomeResult, ZeroStore, home as home_rig


@dataclass(frozen=True)
class HomeRequest:
    """``rig`` to home; ``confirm(text) -> bool``: the operator's answer to the question ``text``
    (neutral, foot strapped); ``jog`` (dψ, dθ deg): move first, slowly; ``forget``: drop the host's
    last pose of this rig (only the operator then vouches for neutral)."""

    rig: RigSpec
    confirm: Callable[[str], bool]
    jog: tuple[float, float] | None = None
    forget: bool = False
    controls: Controls = QUIET


def home(req: HomeRequest) -> HomeResult:
    """Home ``req.rig`` (:func:`hil.homing.home`); the rig is closed afterwards."""
    if req.jog is not None and len(req.jog) != 2:
        raise BadInput(f"expected DPSI,DTHETA in degrees, got {req.jog!r}", where="--jog")
    rig = req.rig.open()
    try:
        return home_rig(rig, ZeroStore(req.rig.state_dir), req.rig.id(), req.confirm, jog=req.jog,
                        forget=req.forget, hint=f"ankle-ocp home --rig {req.rig.backend}", echo=req.controls.echo)
    finally:
        rig.close()
