"""Therapy planning: jerk-limited, time-optimal gimbal motions about the patient's true axes.

Public API (imported lazily, so ``trajectories.moves`` stays light for the executor):

* :class:`RigLimits` (``trajectories.limits``) — gimbal limits, ``RigLimits.load(RIG.toml)``.
* :class:`GimbalState`, :func:`move_to`, :func:`soft_stop`, :class:`OnlineMover` (``trajectories.moves``)
  — ruckig jerk-limited state-to-state moves.
* :class:`Protocol` (``trajectories.protocol``) — ``Protocol.load(PROTOCOL.toml)``.
* :func:`plan_protocol` ``(model, protocol, limits) -> Plan`` (``trajectories.planner``).
* :func:`write_plan`, :func:`read_plan`, :func:`summary_path` (``trajectories.planfile``).
"""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "RigLimits": "trajectories.limits",
    "GimbalState": "trajectories.moves",
    "Trajectory": "trajectories.moves",
    "move_to": "trajectories.moves",
    "soft_stop": "trajectories.moves",
    "OnlineMover": "trajectories.moves",
    "Protocol": "trajectories.protocol",
    "Exercise": "trajectories.protocol",
    "Plan": "trajectories.planner",
    "plan_protocol": "trajectories.planner",
    "plan_exercise": "trajectories.planner",
    "write_plan": "trajectories.planfile",
    "write_summary": "trajectories.planfile",
    "read_plan": "trajectories.planfile",
    "summary_path": "trajectories.planfile",
    "PlanData": "trajectories.planfile",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'trajectories' has no attribute {name!r}")
