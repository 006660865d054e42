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

In pinocchio's manner the description and the workspace are separate: :class:`ChainModel` is the
immutable chain (axes in the rig frame, optional hinge points), :class:`ChainData` the continuation
state (the last solved pose), made by ``model.create_data()`` and starting at neutral. Algorithms
are free functions: :func:`solve_chain` (one pose, continuing from ``data``), :func:`joint_jacobian`
(how the joints turn with the gimbals there), :func:`solve_path`
(a path from neutral), :func:`solve_chains` (many poses at once, vectorised numpy; :func:`solve_chains_batch` for many
patients too) and
:func:`initial_joint_angles` (the identification's start, through :func:`solve_chains`) and
:func:`decompose_orientations` (a measured platform orientation split about the two axes). Angles are degrees at the interface
(gimbal poses and :class:`ChainPose`); :func:`solve_chains` returns radians for the optimisers.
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


@dataclass(frozen=True)
class ChainModel:
    """The closed chain's description: unit TTJ and STJ axes in the rig frame, optional hinge points.

    ``positions`` = (ab, bc, cP) in mm (rig frame) gives the heel point of each solved pose.
    """

    ttj: np.ndarray
    stj: np.ndarray
    positions: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    min_conditioning: float = 1e-8

    def __post_init__(self) -> None:
        T = np.asarray(self.ttj, float) / np.linalg.norm(self.ttj)
        S = np.asarray(self.stj, float) / np.linalg.norm(self.stj)
        if float(np.linalg.norm(np.cross(T, S))) < 1e-6:
            raise ChainError("the TTJ and STJ axes are parallel: the closed chain is singular everywhere")
        object.__setattr__(self, "ttj", T)
        object.__setattr__(self, "stj", S)

    @classmethod
    def from_patient(cls, model, with_positions: bool = True) -> "ChainModel":
        """The chain of a :class:`~ankle_ocp.model.PatientModel`: its axes in the rig frame, and its
        hinge points if it has them (``with_positions``)."""
        return cls(model.ttj_axis_rig(), model.stj_axis_rig(), model.positions_rig() if with_positions else None)

    @classmethod
    def from_angles(cls, axes_rad) -> "ChainModel":
        """The chain of rig-frame axis angles (θz, θy, φz, φy) in radians."""
        tz, ty, pz, py = (float(a) for a in axes_rad)
        return cls(kin.axis_from_angles(tz, ty), kin.axis_from_angles(pz, py))

    def create_data(self) -> "ChainData":
        """A fresh workspace, at neutral."""
        return ChainData()


@dataclass
class ChainData:
    """Continuation state of one walk along the chain: the last solved joint angles (rad)."""

    alpha: float = 0.0
    beta: float = 0.0


def solve_chain(model: ChainModel, data: ChainData, psi_deg: float, theta_deg: float) -> ChainPose:
    """The ankle pose a gimbal pose forces, on the branch nearest ``data``'s last pose (updated).

    Raises :class:`ChainError` where no pose exists or the chain is singular.
    """
    psi, theta = math.radians(psi_deg), math.radians(theta_deg)
    G = kin.gimbal_rotation(psi, theta)
    q = G @ E_Y
    sols, margin = two_axis_solutions(model.ttj, model.stj, E_Y, q)
    if not sols:
        raise ChainError(
            f"no ankle pose reaches gimbal pose psi={psi_deg:.3f} deg, theta={theta_deg:.3f} deg "
            f"with these axes (the foot cannot point its long axis that way)")
    if margin < model.min_conditioning:
        raise ChainError(
            f"closed chain singular at psi={psi_deg:.3f} deg, theta={theta_deg:.3f} deg "
            f"(the two solution branches merge; alpha and beta are not determined)")
    pa, pb = data.alpha, data.beta
    alpha, beta = min(sols, key=lambda s: _wrap(s[0] - pa) ** 2 + _wrap(s[1] - pb) ** 2)
    R = kin.foot_rotation(model.ttj, model.stj, alpha, beta)
    M = G.T @ R
    phi = math.atan2(M[0, 2], M[0, 0])
    data.alpha, data.beta = alpha, beta
    heel = None
    if model.positions is not None:
        heel = tuple(float(x) for x in kin.heel_position(model.ttj, model.stj, alpha, beta, *model.positions))
    return ChainPose(psi_deg, theta_deg, math.degrees(phi), math.degrees(alpha), math.degrees(beta),
                     heel, conditioning=math.sqrt(max(margin, 0.0)))


def joint_jacobian(model: ChainModel, pose: ChainPose) -> np.ndarray:
    """∂(α, β)/∂(ψ, θ) at a solved pose, (2, 2) rad per rad: how the joints turn per gimbal turn.

    Differentiating ``R(T,α)R(S,β)·e_y = u(ψ,θ)``: ``(T×u) dα + (R(T,α)S × u) dβ = (e_z×u) dψ +
    (Rz(ψ)e_x × u) dθ``, three equations (all ⊥ u) for two unknowns, solved by least squares. Its
    transpose maps joint moments to gimbal torques (virtual work; the platform yaw is free). It grows
    without bound towards the branch-merging singularity, where the foot stops following.
    """
    psi, theta, alpha = math.radians(pose.psi_deg), math.radians(pose.theta_deg), math.radians(pose.alpha_deg)
    u = kin.gimbal_rotation(psi, theta) @ E_Y
    s_now = kin.rot_axis(model.ttj, alpha) @ model.stj
    A = np.column_stack([np.cross(model.ttj, u), np.cross(s_now, u)])
    B = np.column_stack([np.cross([0.0, 0.0, 1.0], u), np.cross([math.cos(psi), math.sin(psi), 0.0], u)])
    return np.linalg.lstsq(A, B, rcond=None)[0]


def solve_path(model: ChainModel, psi_deg, theta_deg) -> list[ChainPose]:
    """Solve a sequence of gimbal poses by continuation from neutral."""
    data = model.create_data()
    return [solve_chain(model, data, float(p), float(t)) for p, t in zip(psi_deg, theta_deg)]


def initial_joint_angles(axes_rad, poses_deg: np.ndarray) -> np.ndarray:
    """(n, 2) start for (α, β) in radians at each measured gimbal pose (rows of ``poses_deg``, the
    first two columns ψ, θ): the chain of rig-frame axes ``axes_rad`` solved at all poses at once
    (:func:`solve_chains`, each pose reached from neutral); a pose without solution gets 0; clipped
    to ±1.5 rad; all zeros if the axes are parallel."""
    poses = np.asarray(poses_deg, float)
    q = np.zeros((len(poses), 2))
    try:
        model = ChainModel.from_angles(axes_rad)
    except ChainError:
        return q
    states, ok = solve_chains(model, poses[:, 0], poses[:, 1], min_conditioning=0.0)
    q[ok] = states[ok, :2]
    return np.clip(q, -1.5, 1.5)


def _gimbal_long_axis(psi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``Rz(ψ)Rx(θ)·e_y`` for arrays of angles (rad), components first (3, ...): where the gimbals
    point the foot's long axis."""
    cp, sp, ct, st = np.cos(psi), np.sin(psi), np.cos(theta), np.sin(theta)
    return np.stack([-sp * ct, cp * ct, st])


# vectors below are components first, (3, ...), so that every operation runs on contiguous arrays
def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.stack([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def _rotate(w: np.ndarray, a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rodrigues: rotate vectors ``v`` about the unit axes ``w`` by angles ``a`` (broadcasting)."""
    c, s = np.cos(a), np.sin(a)
    return v * c + _cross(w, v) * s + w * (_dot(v, w) * (1 - c))


def _pk1(w: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Paden-Kahan subproblem 1, vectorised: angle about ``w`` turning each ``u`` into ``v``."""
    up = u - w * _dot(u, w)
    vp = v - w * _dot(v, w)
    return np.arctan2(_dot(_cross(up, vp), w), _dot(up, vp))


def solve_chains(model: ChainModel, psi_deg, theta_deg, steps: int = 5, min_conditioning: float = 0.05
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The closed chain at many gimbal poses at once (vectorised :func:`solve_chain`).

    Each pose is reached by continuation along the straight line from neutral in ``steps`` steps,
    taking at each step the Paden-Kahan branch nearest the previous one (what the twin does on a
    real move from neutral). Returns states (m, 3) = (α, β, φ) in rad and ``ok`` (m,): False
    where a step has no solution or the final pose is closer to the branch-merging singularity
    than ``min_conditioning``. Agrees with :func:`solve_chain` to 1e-14 rad (checked in the tests).
    """
    states, ok = solve_chains_batch(model.ttj[None], model.stj[None], psi_deg, theta_deg, steps, min_conditioning)
    return states[0], ok[0]


def solve_chains_batch(ttj: np.ndarray, stj: np.ndarray, psi_deg, theta_deg, steps: int = 5,
                       min_conditioning: float = 0.05, yaw: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """:func:`solve_chains` for k patients at once: unit axes ``ttj``, ``stj`` (k, 3) in the rig
    frame, the same m gimbal poses for each. Returns states (k, m, 3) rad and ``ok`` (k, m);
    without ``yaw`` the states are (α, β) only (k, m, 2), which is cheaper."""
    T = np.asarray(ttj, float).T[:, :, None]                  # (3, k, 1)
    S = np.asarray(stj, float).T[:, :, None]
    if np.any(np.linalg.norm(_cross(T, S), axis=0) < 1e-6):
        raise ChainError("the TTJ and STJ axes are parallel: the closed chain is singular everywhere")
    P = np.radians(np.column_stack([np.asarray(psi_deg, float).reshape(-1), np.asarray(theta_deg, float).reshape(-1)]))
    k, m = T.shape[1], len(P)
    ey = E_Y[:, None, None]
    c12 = _dot(T, S)                                          # (k, 1)
    cr = _cross(T, S)                                         # (3, k, 1)
    n2 = _dot(cr, cr)
    sy = S[1]                                                 # e_y · S
    pa = np.zeros((k, m))
    pb = np.zeros((k, m))
    ok = np.ones((k, m), bool)
    margin = np.zeros((k, m))
    for s in np.linspace(1.0 / steps, 1.0, steps):
        q = _gimbal_long_axis(P[:, 0] * s, P[:, 1] * s)[:, None, :]  # (3, 1, m)
        qt = _dot(q, T)                                        # (k, m)
        a = (qt - c12 * sy) / n2
        b = (sy - c12 * qt) / n2
        g2 = (1.0 - a * a - b * b - 2 * a * b * c12) / n2
        margin = g2 * n2
        ok &= (g2 >= -1e-9) & (margin >= 1e-8)
        g = np.sqrt(np.clip(g2, 0, None))
        br = []
        for sg in (1.0, -1.0):
            z = a * T + b * S + (sg * g) * cr                  # (3, k, m)
            br.append((_pk1(T, z, q), _pk1(S, ey, z)))
        d0 = _wrap_array(br[0][0] - pa) ** 2 + _wrap_array(br[0][1] - pb) ** 2
        d1 = _wrap_array(br[1][0] - pa) ** 2 + _wrap_array(br[1][1] - pb) ** 2
        pick = d1 < d0
        pa, pb = np.where(pick, br[1][0], br[0][0]), np.where(pick, br[1][1], br[0][1])
    ok &= np.sqrt(np.clip(margin, 0, None)) >= min_conditioning
    if not yaw:
        return np.stack([pa, pb], -1), ok
    # platform yaw: M = Gᵀ R_foot, φ = atan2(M[0,2], M[0,0]), and G·e_x = Rz(ψ)·e_x
    gx = np.stack([np.cos(P[:, 0]), np.sin(P[:, 0]), np.zeros(m)])[:, None, :]
    rex = _rotate(T, pa, _rotate(S, pb, np.array([1.0, 0.0, 0.0])[:, None, None]))
    rez = _rotate(T, pa, _rotate(S, pb, np.array([0.0, 0.0, 1.0])[:, None, None]))
    phi = np.arctan2(_dot(gx, rez), _dot(gx, rex))
    return np.stack([pa, pb, phi], -1), ok


def decompose_orientations(model: ChainModel, psi_deg, theta_deg, phi_deg) -> tuple[np.ndarray, np.ndarray]:
    """The joint angles of measured platform orientations (vectorised): each ``Rz(ψ)Rx(θ)Ry(φ)``
    written as ``R(T,α)·R(S,β)`` about the model's axes.

    The foot is strapped to the platform, so the three encoders give its orientation exactly and
    no continuation is needed: ``R·S = R(T,α)·S`` fixes α, then ``R(T,−α)·R = R(S,β)`` fixes β.
    Returns (m, 2) (α, β) in rad and the residual (m,) in rad: how far the orientation is from
    any pose these axes allow (0 for the true axes; it grows with the model's axis error)."""
    (cp, ct, cf), (sp, st, sf) = (f(np.radians(np.stack([np.ravel(np.asarray(x, float))
                                                         for x in (psi_deg, theta_deg, phi_deg)])))
                                  for f in (np.cos, np.sin))
    rows = ((cp * cf - sp * st * sf, -sp * ct, cp * sf + sp * st * cf),
            (sp * cf + cp * st * sf, cp * ct, sp * sf - cp * st * cf),
            (-ct * sf, st, ct * cf))                       # Rz(ψ)·Rx(θ)·Ry(φ), row by row

    def platform(v: np.ndarray) -> np.ndarray:             # R·v for every pose, (3, m)
        return np.stack([r[0] * v[0] + r[1] * v[1] + r[2] * v[2] for r in rows])

    T, S = model.ttj[:, None], model.stj[:, None]
    x = _cross(S, T)
    x = x / np.linalg.norm(x)                              # a vector perpendicular to S
    rs, rx = platform(S), platform(x)
    alpha = _pk1(T, S, rs)
    beta = _pk1(S, x, _rotate(T, -alpha, rx))
    fit_s = _rotate(T, alpha, S)
    fit_x = _rotate(T, alpha, _rotate(S, beta, x))
    cos_s, cos_x = (np.clip(_dot(a, b), -1.0, 1.0) for a, b in ((fit_s, rs), (fit_x, rx)))
    return np.column_stack([alpha, beta]), np.maximum(np.arccos(cos_s), np.arccos(cos_x))


def _wrap_array(x: np.ndarray) -> np.ndarray:
    return (x + np.pi) % (2 * np.pi) - np.pi
