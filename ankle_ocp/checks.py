"""Limit checks on sampled motions: finite differences of the samples against the rig's limits.

Finite differences of samples taken from a continuous motion are kernel averages of its
derivatives (first difference: mean velocity over the period, second: a hat-weighted mean of the
acceleration, third: a B-spline-weighted mean of the jerk), so a motion whose continuous
derivatives respect the limits also passes these checks; they are what the tests and the
executor can see in a plan CSV.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ankle_ocp.limits import RigLimits


def finite_differences(pos: np.ndarray, dt: float, pad_rest: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(velocity, acceleration, jerk) by 1st/2nd/3rd differences; ``pad_rest`` assumes rest outside."""
    pos = np.asarray(pos, dtype=float)
    if pad_rest:
        pos = np.concatenate([np.repeat(pos[:1], 3, axis=0), pos, np.repeat(pos[-1:], 3, axis=0)])
    v = np.diff(pos, axis=0) / dt
    a = np.diff(pos, 2, axis=0) / dt ** 2
    j = np.diff(pos, 3, axis=0) / dt ** 3
    return v, a, j


@dataclass
class Peaks:
    """Peak |velocity|, |acceleration|, |jerk| per gimbal, as fractions of the limits; joint speed / cap."""

    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    joint_speed: float = 0.0
    end_range: float = 0.0   #: speed toward a ROM end / the end-range speed there (ankle_ocp.rom.EndRange)

    @property
    def worst(self) -> float:
        return float(max(self.velocity.max(), self.acceleration.max(), self.jerk.max(), self.joint_speed,
                         self.end_range))

    def to_dict(self) -> dict:
        return {
            "velocity": [round(float(x), 4) for x in self.velocity],
            "acceleration": [round(float(x), 4) for x in self.acceleration],
            "jerk": [round(float(x), 4) for x in self.jerk],
            "joint_speed": round(float(self.joint_speed), 4),
            "end_range": round(float(self.end_range), 4),
        }


def peaks(gimbal_deg: np.ndarray, limits: RigLimits, dt: float | None = None, joint_deg: np.ndarray | None = None,
          speed_cap_dps: float | None = None, pad_rest: bool = True, end_range=None) -> Peaks:
    """Peaks of ψ, θ samples (columns 0, 1 of ``gimbal_deg``) relative to ``limits``; with
    ``end_range`` = (EndRange, joint bounds) also the joint's speed toward its ROM's ends."""
    dt = limits.dt if dt is None else dt
    g = np.asarray(gimbal_deg, dtype=float)[:, :2]
    if len(g) < 2:
        z = np.zeros(2)
        return Peaks(z, z.copy(), z.copy())
    v, a, j = finite_differences(g, dt, pad_rest)
    js = 0.0
    if joint_deg is not None and speed_cap_dps:
        jv = np.diff(np.asarray(joint_deg, dtype=float), axis=0) / dt
        js = float(np.max(np.abs(jv)) / speed_cap_dps) if len(jv) else 0.0
    er = 0.0
    if joint_deg is not None and end_range is not None:
        er = end_range[0].excess(joint_deg, dt, end_range[1])
    return Peaks(np.max(np.abs(v), axis=0) / limits.vmax, np.max(np.abs(a), axis=0) / limits.amax,
                 np.max(np.abs(j), axis=0) / limits.jmax, js, er)
