"""The digital twin's closed chain: which ankle pose does a commanded gimbal pose force?

The foot is strapped to the platform, so ``R(T,α)·R(S,β) = Rz(ψ)·Rx(θ)·Ry(φ)`` with ψ, θ commanded
and α, β, φ unknown: three equations, three unknowns. Only orientation is imposed (the platform
translates freely in X and Z, the foot slides along Y), and the platform yaw φ is free, so the
constraint is really on the foot's Y axis: ``R(T,α)R(S,β)·e_y = u(ψ,θ) = Rz(ψ)Rx(θ)·e_y``. That is
Paden-Kahan subproblem 2 (two rotations taking a known vector to a known vector), which has a
closed form with zero, one or two solutions; φ then follows from the remaining rotation.

Robustness: the two branches are both computed and the one nearest the previous pose is taken
(continuation along a path, starting from neutral), so a sweep never jumps branch. Where no pose
exists (the foot cannot point its Y axis that way) or the chain is singular (T ∥ S, or the two
branches merge so that α, β are not locally determined) a :class:`ChainError` says so.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ankle_ocp import kinematics as kin
from ankle_ocp.errors import SolverFailure

E_Y = np.array([0.0, 1.0, 0.0])


class ChainError(SolverFailure):
    """No ankle pose fits the commanded gimbal pose, or the closed chain is singular there."""


@dataclass(frozen=True)
class ChainPose:
    """One solved pose of the closed chain (degrees, mm)."""

    psi_deg: float
    theta_deg: float
    phi_deg: float
    alpha_deg: float
    beta_deg: float
    heel_mm: tuple[float, float, float] | None = None
    #: how far from the branch-merging singularity: 0 = singular, 1 = the axes are orthogonal
    conditioning: float = 1.0


def _rotation_angle(w: np.ndarray, u: np.ndarray, v: np.ndarray) -> float:
    """Paden-Kahan subproblem 1: the angle about unit ``w`` that turns ``u`` into ``v``."""
    up = u - w * (w @ u)
    vp = v - w * (w @ v)
    return math.atan2(float(w @ np.cross(up, vp)), float(up @ vp))


def two_axis_solutions(w1: np.ndarray, w2: np.ndarray, p: np.ndarray, q: np.ndarray,
                       tol: float = 1e-9) -> tuple[list[tuple[float, float]], float]:
    """All (a1, a2) with ``R(w1,a1)·R(w2,a2)·p = q`` (Paden-Kahan subproblem 2, axes through 0).

    Returns the solutions (0, 1 or 2) and ``γ²·|w1×w2|²/|p|²``, which is 0 where the branches merge.
    """
    c12 = float(w1 @ w2)
    cross = np.cross(w1, w2)
    n2 = float(cross @ cross)
    if n2 < 1e-12:
        raise ChainError("the two joint axes are parallel: the closed chain is singular")
    a = (float(w1 @ q) - c12 * float(w2 @ p)) / n2
    b = (float(w2 @ p) - c12 * float(w1 @ q)) / n2
    g2 = (float(p @ p) - a * a - b * b - 2 * a * b * c12) / n2
    margin = g2 * n2 / float(p @ p)
    if g2 < -tol:
        return [], margin
    g = math.sqrt(max(g2, 0.0))
    sols = []
    for sgn in ((1.0,) if g == 0.0 else (1.0, -1.0)):
        z = a * w1 + b * w2 + sgn * g * cross
        a2 = _rotation_angle(w2, p, z)
        a1 = _rotation_angle(w1, z, q)
        sols.append((a1, a2))
    return sols, margin


def _wrap(x: float) -> float:
    return (x + math.pi) % (2 * math.pi) - math.pi


class ClosedChain:
    """Solve the rig + ankle closed chain for given axes (rig frame) and optional hinge points.

    ``ClosedChain(T, S).solve(psi_deg, theta_deg)`` → :class:`ChainPose`. The object remembers the
    last pose for continuation; :meth:`reset` returns to neutral.
    """

    def __init__(self, ttj_axis: np.ndarray, stj_axis: np.ndarray,
                 positions: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                 min_conditioning: float = 1e-8):
        self.T = np.asarray(ttj_axis, float) / np.linalg.norm(ttj_axis)
        self.S = np.asarray(stj_axis, float) / np.linalg.norm(stj_axis)
        if float(np.linalg.norm(np.cross(self.T, self.S))) < 1e-6:
            raise ChainError("the TTJ and STJ axes are parallel: the closed chain is singular everywhere")
        self.positions = positions
        self.min_conditioning = min_conditioning
        self.reset()

    @classmethod
    def from_model(cls, model) -> "ClosedChain":
        return cls(model.ttj_axis_rig(), model.stj_axis_rig(), model.positions_rig())

    def reset(self) -> None:
        self._prev = (0.0, 0.0)

    def solve(self, psi_deg: float, theta_deg: float) -> ChainPose:
        psi, theta = math.radians(psi_deg), math.radians(theta_deg)
        G = kin.gimbal_rotation(psi, theta)
        q = G @ E_Y
        sols, margin = two_axis_solutions(self.T, self.S, E_Y, q)
        if not sols:
            raise ChainError(
                f"no ankle pose reaches gimbal pose psi={psi_deg:.3f} deg, theta={theta_deg:.3f} deg "
                f"with these axes (the foot cannot point its long axis that way)")
        if margin < self.min_conditioning:
            raise ChainError(
                f"closed chain singular at psi={psi_deg:.3f} deg, theta={theta_deg:.3f} deg "
                f"(the two solution branches merge; alpha and beta are not determined)")
        pa, pb = self._prev
        alpha, beta = min(sols, key=lambda s: _wrap(s[0] - pa) ** 2 + _wrap(s[1] - pb) ** 2)
        R = kin.foot_rotation(self.T, self.S, alpha, beta)
        M = G.T @ R
        phi = math.atan2(M[0, 2], M[0, 0])
        self._prev = (alpha, beta)
        heel = None
        if self.positions is not None:
            heel = tuple(float(x) for x in kin.heel_position(self.T, self.S, alpha, beta, *self.positions))
        return ChainPose(psi_deg, theta_deg, math.degrees(phi), math.degrees(alpha), math.degrees(beta),
                         heel, conditioning=math.sqrt(max(margin, 0.0)))

    def solve_path(self, psi_deg: np.ndarray, theta_deg: np.ndarray) -> list[ChainPose]:
        """Solve a sequence of poses by continuation from neutral."""
        self.reset()
        return [self.solve(float(p), float(t)) for p, t in zip(psi_deg, theta_deg)]
