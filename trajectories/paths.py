"""Geometric paths of the exercises: s ∈ [0, 1] → joint angles (α, β) → gimbal angles (ψ, θ) and yaw φ.

A stroke's path is defined in clinical coordinates (dorsiflexion d, inversion i; negative = PF /
EV) and turned into the model's joint angles with :meth:`PatientModel.joint_from_clinical` signs,
so "dorsiflexion" means the same motion whatever sign the identified axis has. The rig's gimbal
angles follow from ``R_platform = R_foot``: ``(ψ, θ, φ) = zxy_angles(foot_rotation(T, S, α, β))``
with the rig-frame axes of the model, evaluated by the shared kinematics (CasADi, mapped).

* :class:`LinePath` — straight line in (d, i): dfpf (i = 0, TTJ only), inev (d = 0, STJ only) and
  the moves from/to neutral.
* :class:`LoopPath` — circumduction: ``d = g_d(cos u)``, ``i = g_i(sin u)`` with
  ``g(x) = A·x·exp(k x)``, a smooth (analytic) closed loop through (df, 0), (0, inv), (−pf, 0),
  (0, −ev) whose extremes are exactly those end points (g is monotone for |k| < 1; for very
  lopsided end points, ratio > e^1.8 ≈ 6, k is clipped and the loop stays inside the larger end).

:class:`PathFit` is a Chebyshev fit of ψ(s), θ(s), α(s), β(s) (degree chosen so the fit is within
1e-4°; it only shapes the timing) whose derivatives feed the OCP and toppra; the final plan always samples the exact map.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from numpy.polynomial import chebyshev as C

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp import kinematics as kin
from ankle_ocp.model import PatientModel

K_MAX = 0.9


@dataclass(frozen=True)
class LinePath:
    """Straight line in clinical (d, i) degrees from ``start`` to ``end``."""

    start: tuple[float, float]
    end: tuple[float, float]

    def clinical(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)[:, None]
        a, b = np.asarray(self.start), np.asarray(self.end)
        return a + s * (b - a)

    @property
    def length_deg(self) -> float:
        return float(np.linalg.norm(np.subtract(self.end, self.start)))

    def reversed(self) -> "LinePath":
        return LinePath(self.end, self.start)


def _g_params(pos: float, neg: float) -> tuple[float, float]:
    """(A, k) of ``g(x) = A x e^{kx}`` with g(1) = pos, g(−1) = −neg (k clipped to keep g monotone)."""
    k = 0.5 * math.log(pos / neg)
    if abs(k) > K_MAX:
        k = math.copysign(K_MAX, k)
    A = min(pos / math.exp(k), neg / math.exp(-k))
    return A, k


@dataclass(frozen=True)
class LoopPath:
    """Circumduction loop (or an arc of it) in clinical degrees, u from ``u0`` to ``u1`` (rad)."""

    df: float
    pf: float
    inv: float
    ev: float
    u0: float = 0.0
    u1: float = 2 * math.pi

    def clinical(self, s: np.ndarray) -> np.ndarray:
        u = self.u0 + np.asarray(s, dtype=float) * (self.u1 - self.u0)
        Ad, kd = _g_params(self.df, self.pf)
        Ai, ki = _g_params(self.inv, self.ev)
        x, y = np.cos(u), np.sin(u)
        return np.column_stack([Ad * x * np.exp(kd * x), Ai * y * np.exp(ki * y)])

    @property
    def length_deg(self) -> float:
        c = self.clinical(np.linspace(0, 1, 400))
        return float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))

    def reversed(self) -> "LoopPath":
        return LoopPath(self.df, self.pf, self.inv, self.ev, self.u1, self.u0)


Path = LinePath | LoopPath


@lru_cache(maxsize=None)
def _gimbal_function(n: int) -> ca.Function:
    T, S = ca.SX.sym("T", 3), ca.SX.sym("S", 3)
    a, b = ca.SX.sym("a"), ca.SX.sym("b")
    psi, theta, phi = kin.zxy_angles(kin.foot_rotation(T, S, a, b))
    f = ca.Function("gimbal_of_joint", [T, S, a, b], [ca.vertcat(psi, theta, phi)])
    return f.map(n) if n > 1 else f


class GimbalMap:
    """Joint angles (α, β) → rig angles (ψ, θ, φ) for one patient model (all degrees, vectorised)."""

    def __init__(self, model: PatientModel):
        self.model = model
        self.T = np.asarray(model.ttj_axis_rig(), dtype=float)
        self.S = np.asarray(model.stj_axis_rig(), dtype=float)
        self.signs = np.array(model.clinical_signs(), dtype=float)

    def joint_of_clinical(self, clin: np.ndarray) -> np.ndarray:
        return np.asarray(clin, dtype=float) * self.signs

    def clinical_of_joint(self, joint: np.ndarray) -> np.ndarray:
        return np.asarray(joint, dtype=float) * self.signs

    @casadi_serial
    def gimbal(self, joint_deg: np.ndarray) -> np.ndarray:
        j = np.radians(np.atleast_2d(np.asarray(joint_deg, dtype=float)))
        n = j.shape[0]
        out = np.asarray(_gimbal_function(n)(self.T, self.S, j[:, 0], j[:, 1])).reshape(3, n).T
        return np.degrees(out)

    def sample(self, path: Path, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(joint (n,2), gimbal ψθφ (n,3)) along ``path`` at parameters ``s``, degrees."""
        joint = self.joint_of_clinical(path.clinical(s))
        return joint, self.gimbal(joint)


@dataclass
class PathFit:
    """Chebyshev series (in x = 2s − 1) of [ψ, θ, α, β](s) and their s-derivatives up to third order."""

    coef: np.ndarray  #: (4, D+1): ψ, θ, α, β
    degree: int
    max_error_deg: float

    def derivative_coefs(self, order: int) -> np.ndarray:
        """(4, D+1) coefficients of the ``order``-th derivative w.r.t. s (zero padded)."""
        out = np.zeros_like(self.coef)
        for r in range(4):
            c = C.chebder(self.coef[r], m=order, scl=2.0) if order else self.coef[r]
            out[r, :len(c)] = c
        return out

    def eval(self, s: np.ndarray, order: int = 0) -> np.ndarray:
        x = 2 * np.asarray(s, dtype=float) - 1
        d = self.derivative_coefs(order)
        return np.stack([C.chebval(x, d[r]) for r in range(4)], axis=-1)


def fit_path(gmap: GimbalMap, path: Path, tol_deg: float = 1e-4, degrees: tuple[int, ...] = (12, 24, 32, 48)) -> PathFit:
    """Fit ψ, θ, α, β along ``path`` by Chebyshev interpolation; raise degree until within ``tol_deg``."""
    check = np.linspace(0, 1, 501)
    jc, gc = gmap.sample(path, check)
    exact = np.column_stack([gc[:, :2], jc])
    err = math.inf
    for D in degrees:
        x = np.cos(np.pi * (np.arange(D + 1) + 0.5) / (D + 1))  # Chebyshev points of the first kind
        j, g = gmap.sample(path, (x + 1) / 2)
        vals = np.column_stack([g[:, :2], j])
        coef = np.stack([C.chebfit(x, vals[:, r], D) for r in range(4)])
        fit = PathFit(coef, D, 0.0)
        err = float(np.max(np.abs(fit.eval(check) - exact)))
        fit.max_error_deg = err
        if err <= tol_deg:
            return fit
    return fit
