"""The protocol designer's preview: the plan of a protocol drawn as it is edited.

The plan is the planner's own (:func:`trajectories.planner.plan_protocol`, the function the
pipeline's ``plan`` stage calls), sampled down for the page; nothing is written.
"""
from __future__ import annotations

import numpy as np

from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from trajectories.planner import plan_protocol
from trajectories.protocol import Protocol

#: the preview's series are sent at this rate (Hz), not the 100 Hz of the plan
PREVIEW_RATE_HZ = 20.0


def preview(model: PatientModel, protocol: Protocol, limits: RigLimits | None = None) -> dict:
    """The plan of ``protocol`` for ``model`` as the page draws it: joint (DF+, INV+) and gimbal
    angles over time at :data:`PREVIEW_RATE_HZ`, the duration and the planner's warnings."""
    limits = limits or RigLimits()
    plan = plan_protocol(model, protocol, limits)
    step = max(1, int(round(limits.control_rate_hz / PREVIEW_RATE_HZ)))
    s_df, s_inv = model.clinical_signs()
    idx = np.r_[np.arange(0, len(plan.t), step), len(plan.t) - 1]
    r = lambda a: [round(float(x), 3) for x in a]      # noqa: E731 - a column to JSON
    return {"duration_s": round(plan.duration, 2), "t": r(plan.t[idx]),
            "df": r(s_df * plan.alpha_deg[idx]), "inv": r(s_inv * plan.beta_deg[idx]),
            "psi": r(plan.psi_deg[idx]), "theta": r(plan.theta_deg[idx]),
            "warnings": list(plan.summary.get("warnings", [])),
            "exercises": [{"label": e["label"], "duration_s": e["duration_s"]} for e in plan.summary["exercises"]]}
