"""Does the foot move as the model says? The host's check of the model at run time.

The three encoders give the foot's orientation exactly, so a wrong model (another patient's, the
other foot's, a strapping mistake) shows at every pose: at the measured gimbal angles (ψ, θ) the
model's closed chain predicts the platform yaw φ the foot must take; the platform encoder measures
the yaw it does take. The two agree, for the patient the model describes, within what the model's
own uncertainty and the encoders allow:

* the model's 95 % axis cones: the yaw the chain predicts for axes tilted to the rim of each cone
  (four directions per axis), its largest departure from the model's own prediction;
* the encoders' resolution: one count of each gimbal (0.25°) moves the prediction by up to
  |∂φ/∂ψ|·0.25 + |∂φ/∂θ|·0.25, one count of the platform (0.09°) the measurement.

:class:`ModelConsistency` gives, for one measured pose, the yaw measured and predicted and that
tolerance (:class:`YawCheck`); a pose the model's chain cannot reach at all disagrees by any
tolerance. The host (:mod:`hil.stream`) stops a motion whose disagreement lasts
:data:`HOLD_S` (about a second: a servo's transient, a backlash step do not).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ankle_ocp import kinematics as kin
from ankle_ocp.chain import ChainModel, solve_chains_batch
from ankle_ocp.model import PatientModel

#: a disagreement beyond the tolerance this long (s) stops the motion
HOLD_S = 1.0
#: one encoder count, deg: ψ, θ (1440/rev) and the platform φ (4096/rev)
COUNT_DEG = (0.25, 0.25, 360.0 / 4096)
#: continuation steps from neutral of the chain solve (the branch the foot is on)
STEPS = 2


@dataclass(frozen=True)
class YawCheck:
    """One pose: the platform yaw measured and the one the model's chain predicts, and how far
    apart they may be (deg). ``predicted_deg`` is nan where the model has no pose at all."""

    psi_deg: float
    theta_deg: float
    measured_deg: float
    predicted_deg: float
    tolerance_deg: float

    @property
    def off_deg(self) -> float:
        """|measured − predicted| (inf where the model cannot reach the gimbal angles)."""
        return abs(self.measured_deg - self.predicted_deg) if math.isfinite(self.predicted_deg) else math.inf

    @property
    def beyond(self) -> bool:
        return not self.off_deg <= self.tolerance_deg

    def text(self) -> str:
        if not math.isfinite(self.predicted_deg):
            return (f"the model has no ankle pose at psi {self.psi_deg:.2f}, theta {self.theta_deg:.2f} deg, "
                    f"where the platform yaw was measured at {self.measured_deg:.2f} deg")
        return (f"platform yaw measured {self.measured_deg:.2f} deg at psi {self.psi_deg:.2f}, theta "
                f"{self.theta_deg:.2f} deg, the model's chain {self.predicted_deg:.2f} deg: {self.off_deg:.2f} deg apart "
                f"(tolerance {self.tolerance_deg:.2f} deg: its 95% cones and the encoders' resolution)")


def _tilted(axis: np.ndarray, cone_deg: float) -> list[np.ndarray]:
    """``axis`` tilted by ``cone_deg`` in four directions perpendicular to it."""
    if cone_deg <= 0.0:
        return []
    a = axis / np.linalg.norm(axis)
    u = np.cross(a, [0.0, 0.0, 1.0] if abs(a[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    return [kin.rot_axis(w, math.radians(cone_deg)) @ a for w in (u, -u, v, -v)]


class ModelConsistency:
    """The yaw check of ``model`` (its axes and 95 % cones); ``name`` says which model in the
    stop line (e.g. its file)."""

    def __init__(self, model: PatientModel, name: str = "the model"):
        self.model, self.name = model, name
        chain = ChainModel.from_patient(model, with_positions=False)
        T, S = chain.ttj, chain.stj
        ttj = [T] + _tilted(T, model.ttj_ci95_deg or 0.0) + [T] * (4 if model.stj_ci95_deg else 0)
        stj = [S] + [S] * (4 if model.ttj_ci95_deg else 0) + _tilted(S, model.stj_ci95_deg or 0.0)
        self.ttj, self.stj = np.array(ttj), np.array(stj)

    def describe(self) -> str:
        cones = [c for c in (self.model.ttj_ci95_deg, self.model.stj_ci95_deg) if c is not None]
        cone = f"its 95% cones up to {max(cones):.2f} deg" if cones else "no 95% cones in the model"
        return (f"the platform yaw against {self.name}'s chain at the measured gimbal angles, tolerance {cone} "
                f"and one count of each encoder, for {HOLD_S:g} s")

    def check(self, psi_deg: float, theta_deg: float, phi_deg: float) -> YawCheck:
        """The measured pose (deg) against the model (one batched chain solve of the cones' axes at
        the pose and at one count either way on each gimbal)."""
        r = COUNT_DEG[0]
        psi = np.array([psi_deg, psi_deg + r, psi_deg - r, psi_deg, psi_deg])
        theta = np.array([theta_deg, theta_deg, theta_deg, theta_deg + COUNT_DEG[1], theta_deg - COUNT_DEG[1]])
        st, ok = solve_chains_batch(self.ttj, self.stj, psi, theta, steps=STEPS, min_conditioning=0.0)
        if not ok[0, 0]:
            return YawCheck(psi_deg, theta_deg, phi_deg, math.nan, 0.0)
        phi = np.degrees(st[..., 2])
        use = ok[:, 0]
        cones = float(np.max(np.abs(phi[use, 0] - phi[0, 0])))
        res = ok[0, 1:]
        counts = float(np.max(np.abs(phi[0, 1:][res] - phi[0, 0]))) if res.any() else 0.0
        return YawCheck(psi_deg, theta_deg, phi_deg, float(phi[0, 0]), cones + counts + COUNT_DEG[2])
