"""The paper's kinematics, written once and evaluated both numerically (numpy) and symbolically (CasADi).

Every formula below is a plain function of its arguments; the *backend* (numpy or CasADi) is chosen
from the argument types, so the identification NLP, the planner's OCP and the numeric simulator all
use the very same lines. Conventions (docs/formats.md#frames, paper eqs. 1-5 and Fig. 7):

* Frame A (tibia): X anterior, Y up, Z lateral for a right foot.
* TTJ axis in A: ``T = [cos θz cos θy, sin θz, −cos θz sin θy]`` (eq. 1); STJ axis in B likewise (eq. 2).
* ``R_foot = R(T, α) · R(S, β)`` with R built from Euler parameters (eqs. 3-5).
* ``R_platform = Rz(ψ) · Rx(θ) · Ry(φ)`` (outer gimbal ψ about Z, inner θ about X, platform yaw φ).
* Heel point ``P_A = ab + R_AB·bc + R_AC·cP`` (eq. 10).

All angles are in radians here; the file formats and the command line use degrees.
"""
from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


class _NumpyOps:
    """numpy flavour of the few operations the formulas need."""

    cos = staticmethod(np.cos)
    sin = staticmethod(np.sin)
    atan2 = staticmethod(np.arctan2)
    asin = staticmethod(lambda x: np.arcsin(np.clip(x, -1.0, 1.0)))
    sqrt = staticmethod(np.sqrt)

    @staticmethod
    def vec(*xs: Any) -> np.ndarray:
        return np.array([float(x) if np.ndim(x) == 0 else x for x in xs], dtype=float)

    @staticmethod
    def mat(rows: list[list[Any]]) -> np.ndarray:
        return np.array(rows, dtype=float)

    @staticmethod
    def mm(a: Any, b: Any) -> np.ndarray:
        return np.asarray(a) @ np.asarray(b)

    @staticmethod
    def entry(v: Any, i: int, j: int | None = None) -> Any:
        v = np.asarray(v)
        return v[i] if j is None else v[i, j]

    @staticmethod
    def dot(a: Any, b: Any) -> Any:
        return float(np.dot(np.ravel(a), np.ravel(b)))

    @staticmethod
    def transpose(a: Any) -> np.ndarray:
        return np.asarray(a).T


class _CasadiOps:
    """CasADi flavour: the same operations on SX/MX expressions."""

    cos = staticmethod(ca.cos)
    sin = staticmethod(ca.sin)
    atan2 = staticmethod(ca.atan2)
    asin = staticmethod(ca.asin)
    sqrt = staticmethod(ca.sqrt)

    @staticmethod
    def vec(*xs: Any) -> Any:
        return ca.vertcat(*xs)

    @staticmethod
    def mat(rows: list[list[Any]]) -> Any:
        return ca.vertcat(*[ca.horzcat(*r) for r in rows])

    @staticmethod
    def mm(a: Any, b: Any) -> Any:
        return ca.mtimes(a, b)

    @staticmethod
    def entry(v: Any, i: int, j: int | None = None) -> Any:
        return v[i] if j is None else v[i, j]

    @staticmethod
    def dot(a: Any, b: Any) -> Any:
        return ca.dot(a, b)

    @staticmethod
    def transpose(a: Any) -> Any:
        return a.T


def ops(*args: Any) -> type[_NumpyOps] | type[_CasadiOps]:
    """Pick the backend: CasADi as soon as one argument is symbolic (or a DM), else numpy."""
    for a in args:
        if isinstance(a, _CASADI_TYPES):
            return _CasadiOps
        if isinstance(a, (list, tuple)) and any(isinstance(x, _CASADI_TYPES) for x in a):
            return _CasadiOps
    return _NumpyOps


def _as_vec(m: Any, u: Any) -> Any:
    """Accept a list/tuple of three entries as a vector in either backend."""
    if isinstance(u, (list, tuple)):
        return m.vec(*u)
    return u


# --- axes (eqs. 1-2) --------------------------------------------------------------------------

def axis_from_angles(angle_z: Any, angle_y: Any) -> Any:
    """Unit axis from the paper's two angles: elevation from the X-Z plane and azimuth from +X.

    ``[cos z cos y, sin z, −cos z sin y]``; the same form for T(θz, θy) and S(φz, φy).
    """
    m = ops(angle_z, angle_y)
    cz, sz, cy, sy = m.cos(angle_z), m.sin(angle_z), m.cos(angle_y), m.sin(angle_y)
    return m.vec(cz * cy, sz, -cz * sy)


def angles_from_axis(u: Any) -> tuple[Any, Any]:
    """Inverse of :func:`axis_from_angles` (for a unit vector): ``(asin u_y, atan2(−u_z, u_x))``."""
    m = ops(u)
    return m.asin(m.entry(u, 1)), m.atan2(-m.entry(u, 2), m.entry(u, 0))


# --- rotations --------------------------------------------------------------------------------

def rot_axis(u: Any, angle: Any) -> Any:
    """Rotation by ``angle`` about unit vector ``u`` from Euler parameters (paper eqs. 3-5).

    With ``e = u sin(a/2)``, ``e0 = cos(a/2)``:  ``R = (e0² − e·e) I + 2 e eᵀ + 2 e0 [e]×``.
    """
    m = ops(u, angle)
    u = _as_vec(m, u)
    s, e0 = m.sin(angle / 2), m.cos(angle / 2)
    e1, e2, e3 = m.entry(u, 0) * s, m.entry(u, 1) * s, m.entry(u, 2) * s
    return m.mat([
        [e0 * e0 + e1 * e1 - e2 * e2 - e3 * e3, 2 * (e1 * e2 - e0 * e3), 2 * (e1 * e3 + e0 * e2)],
        [2 * (e1 * e2 + e0 * e3), e0 * e0 - e1 * e1 + e2 * e2 - e3 * e3, 2 * (e2 * e3 - e0 * e1)],
        [2 * (e1 * e3 - e0 * e2), 2 * (e2 * e3 + e0 * e1), e0 * e0 - e1 * e1 - e2 * e2 + e3 * e3],
    ])


def rot_x(a: Any) -> Any:
    m = ops(a)
    c, s = m.cos(a), m.sin(a)
    return m.mat([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: Any) -> Any:
    m = ops(a)
    c, s = m.cos(a), m.sin(a)
    return m.mat([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: Any) -> Any:
    m = ops(a)
    c, s = m.cos(a), m.sin(a)
    return m.mat([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def platform_rotation(psi: Any, theta: Any, phi: Any) -> Any:
    """Orientation of the central platform: ``Rz(ψ)·Rx(θ)·Ry(φ)`` (outer, inner gimbal, platform yaw)."""
    m = ops(psi, theta, phi)
    return m.mm(m.mm(rot_z(psi), rot_x(theta)), rot_y(phi))


def gimbal_rotation(psi: Any, theta: Any) -> Any:
    """Orientation of the inner gimbal ring, ``Rz(ψ)·Rx(θ)``: what the two motors impose."""
    m = ops(psi, theta)
    return m.mm(rot_z(psi), rot_x(theta))


def zxy_angles(R: Any) -> tuple[Any, Any, Any]:
    """Decompose ``R = Rz(ψ)Rx(θ)Ry(φ)`` → (ψ, θ, φ), with θ in [−90°, 90°].

    ``R[2,1] = sin θ``, ``(R[0,1], R[1,1]) ∝ (−sin ψ, cos ψ)``, ``(R[2,0], R[2,2]) ∝ (−sin φ, cos φ)``;
    singular at θ = ±90° (gimbal lock), which the planner keeps well away from.
    """
    m = ops(R)
    theta = m.asin(m.entry(R, 2, 1))
    psi = m.atan2(-m.entry(R, 0, 1), m.entry(R, 1, 1))
    phi = m.atan2(-m.entry(R, 2, 0), m.entry(R, 2, 2))
    return psi, theta, phi


def xyz_body_angles(R: np.ndarray) -> tuple[float, float, float]:
    """Decompose ``R = Rx(a)·Ry(b)·Rz(c)`` (body-fixed x-y-z, OpenSim's frame orientation) → (a, b, c)."""
    R = np.asarray(R, float)
    return (float(np.arctan2(-R[1, 2], R[2, 2])), float(np.arcsin(np.clip(R[0, 2], -1.0, 1.0))),
            float(np.arctan2(-R[0, 1], R[0, 0])))


def z_onto(axis: np.ndarray) -> np.ndarray:
    """The shortest rotation taking +Z onto the unit ``axis`` (numpy): a joint frame whose Z is the axis."""
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    n = np.cross([0.0, 0.0, 1.0], u)
    s = float(np.linalg.norm(n))
    if s < 1e-12:
        return np.eye(3) if u[2] > 0 else np.diag([1.0, -1.0, -1.0])
    return rot_axis(n / s, float(np.arctan2(s, u[2])))


def foot_rotation(T: Any, S: Any, alpha: Any, beta: Any) -> Any:
    """Orientation of the foot (link C) in A: ``R(T, α)·R(S, β)`` (paper eq. 5)."""
    m = ops(T, S, alpha, beta)
    return m.mm(rot_axis(T, alpha), rot_axis(S, beta))


def heel_position(T: Any, S: Any, alpha: Any, beta: Any, ab: Any, bc: Any, cP: Any) -> Any:
    """Heel point in A: ``ab + R_AB·bc + R_AC·cP`` (paper eq. 10); lengths in mm."""
    m = ops(T, S, alpha, beta, ab, bc, cP)
    ab, bc, cP = _as_vec(m, ab), _as_vec(m, bc), _as_vec(m, cP)
    R_ab = rot_axis(T, alpha)
    R_ac = m.mm(R_ab, rot_axis(S, beta))
    return ab + m.mm(R_ab, bc) + m.mm(R_ac, cP)


def rotation_error(R_measured: Any, R_model: Any) -> Any:
    """Small-angle rotation error vector (rad) of ``R_modelᵀ·R_measured``, expressed in A.

    ``vee(skew(R_measured R_modelᵀ))``: for a small error δ this is δ itself (to first order), and
    ``‖R_measured − R_model‖_F² = 8 sin²(|δ|/2) ≈ 2|δ|²``, so it is the paper's Frobenius term
    expressed as three independent components.
    """
    m = ops(R_measured, R_model)
    E = m.mm(R_measured, m.transpose(R_model))
    return m.vec(
        (m.entry(E, 2, 1) - m.entry(E, 1, 2)) / 2,
        (m.entry(E, 0, 2) - m.entry(E, 2, 0)) / 2,
        (m.entry(E, 1, 0) - m.entry(E, 0, 1)) / 2,
    )


def encoder_directions(psi: Any, theta: Any, phi: Any) -> Any:
    """Columns: the rotation axes (in A) that an error in ψ, θ, φ turns the platform about.

    ``dR·Rᵀ = [ω]× dψ ... `` with ω_ψ = e_z, ω_θ = Rz(ψ) e_x, ω_φ = Rz(ψ)Rx(θ) e_y. Used to map
    encoder noise (per encoder resolution) into rotation error, for weighting and Fisher information.
    """
    m = ops(psi, theta, phi)
    cps, sps, cth, sth = m.cos(psi), m.sin(psi), m.cos(theta), m.sin(theta)
    return m.mat([
        [0, cps, -sps * cth],
        [0, sps, cps * cth],
        [1, 0, sth],
    ])


# --- mirrored (left) feet ---------------------------------------------------------------------

MIRROR_Z = np.diag([1.0, 1.0, -1.0])


def mirror_z(v: Any) -> Any:
    """Mirror a vector across the sagittal plane (Z → −Z): left foot ↔ right-foot frame."""
    m = ops(v)
    v = _as_vec(m, v)
    return m.vec(m.entry(v, 0), m.entry(v, 1), -m.entry(v, 2))


# --- compiled CasADi functions (numeric evaluation of the same expressions in batches) ----------

def _build_functions() -> dict[str, ca.Function]:
    tz, ty, pz, py, a, b = (ca.SX.sym(n) for n in ("tz", "ty", "pz", "py", "a", "b"))
    ab, bc, cP = ca.SX.sym("ab", 3), ca.SX.sym("bc", 3), ca.SX.sym("cP", 3)
    T, S = axis_from_angles(tz, ty), axis_from_angles(pz, py)
    R = foot_rotation(T, S, a, b)
    P = heel_position(T, S, a, b, ab, bc, cP)
    return {
        "foot_rotation": ca.Function("foot_rotation", [tz, ty, pz, py, a, b], [R]),
        "heel_position": ca.Function("heel_position", [tz, ty, pz, py, a, b, ab, bc, cP], [P]),
    }


_FUNCS: dict[str, ca.Function] | None = None


def casadi_function(name: str) -> ca.Function:
    """Compiled CasADi Function of a formula above (``foot_rotation``, ``heel_position``)."""
    global _FUNCS
    if _FUNCS is None:
        _FUNCS = _build_functions()
    return _FUNCS[name]
