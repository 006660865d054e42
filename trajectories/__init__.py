"""Therapy planning: jerk-limited, time-optimal gimbal motions about the patient's true axes.

Public API (imported lazily, so ``ankle_ocp.moves`` stays light for the executor):

* :class:`RigLimits` (``ankle_ocp.limits``) — gimbal limits, ``RigLimits.load(RIG.toml)``.
* :class:`GimbalState`, :func:`move_to`, :func:`soft_stop`, :class:`OnlineMover` (``ankle_ocp.moves``)
  — ruckig jerk-limited state-to-state moves.
* :class:`Protocol` (``trajectories.protocol``) — ``Protocol.load(PROTOCOL.toml)``.
* :func:`plan_protocol` ``(model, protocol, limits) -> Plan`` (``trajectories.planner``).
* :func:`write_plan`, :func:`read_plan`, :func:`summary_path` (``ankle_ocp.formats.plan``).
"""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "RigLimits": "ankle_ocp.limits",
    "GimbalState": "ankle_ocp.moves",
    "Trajectory": "ankle_ocp.moves",
    "move_to": "ankle_ocp.moves",
    "soft_stop": "ankle_ocp.moves",
    "OnlineMover": "ankle_ocp.moves",
    "Protocol": "trajectories.protocol",
    "Exercise": "trajectories.protocol",
    "Plan": "trajectories.planner",
    "plan_protocol": "trajectories.planner",
    "plan_exercise": "trajectories.planner",
    "write_plan": "ankle_ocp.formats.plan",
    "write_summary": "ankle_ocp.formats.plan",
    "read_plan": "ankle_ocp.formats.plan",
    "summary_path": "ankle_ocp.formats.plan",
    "PlanData": "ankle_ocp.formats.plan",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'trajectories' has no attribute {name!r}")
