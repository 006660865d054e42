"""Therapy planning: jerk-limited, time-optimal gimbal motions about the patient's true axes.

Public API:

* :class:`Protocol`, :class:`Exercise` (``trajectories.protocol``) — ``Protocol.load(PROTOCOL.toml)``.
* :func:`plan_protocol` ``(model, protocol, limits) ->`` :class:`ankle_ocp.formats.plan.Plan`, :func:`plan_exercise`
  (``trajectories.planner``).

What a plan is made of and written as lives in the shared domain: the rig limits
(:class:`ankle_ocp.limits.RigLimits`), the ruckig moves (:mod:`ankle_ocp.moves`) and the plan file
(:mod:`ankle_ocp.formats.plan`).
"""
from trajectories.planner import plan_exercise, plan_protocol
from trajectories.protocol import Exercise, Protocol

__all__ = ["Exercise", "Protocol", "plan_exercise", "plan_protocol"]
