"""Per-sample residuals of the identification problem, as CasADi Functions built once.

Each sample i gives the measured platform orientation ``R_Pi = Rz(ψ_i)Rx(θ_i)Ry(φ_i)`` and,
optionally, the heel point ``P_i``. The model predicts ``R_Fi = R(T,α_i)R(S,β_i)`` and
``H_i·cP`` (paper eqs. 5, 10). Two orientation objectives are provided:

``paper``  the paper's Frobenius distance ``‖R_Pi − R_Fi‖_F²`` (eq. 9), weighted by the angular
           resolution of the encoders: divided by ``4σ_r²`` with ``σ_r² = (σ_ψ²+σ_θ²+σ_φ²)/3``
           so that one σ of rotation error costs ½ (``‖ΔR‖_F² ≈ 2|δ|²``).
``ml``     maximum likelihood: the rotation error ``δ_i`` is mapped back to the three encoder
           readings (``δ = E(ψ,θ,φ)·ε`` where E's columns are the axes each encoder turns about)
           and each reading's error is divided by its own σ. This uses that the platform encoder
           is ~3× finer than the gimbal encoders, which the equal-weight matrix distance ignores.

Position residuals (eq. 11) are divided by the heel-position σ (mm). Everything is whitened, so
the objective is ½·χ² and the Gauss-Newton information matrix is ``JᵀJ``.

The Functions take one sample; the NLP maps them over all samples with ``Function.map`` so the
expression graph does not grow with n.
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from ankle_ocp import kinematics as kin

ESTIMATORS = ("paper", "ml")


@lru_cache(maxsize=None)
def rotation_residual(estimator: str) -> ca.Function:
    """``r(axes[4], ab[2], meas[3], sigma[3]) → 3-vector`` whitened orientation residual of one sample."""
    ax = ca.SX.sym("axes", 4)
    q = ca.SX.sym("alpha_beta", 2)
    meas = ca.SX.sym("psi_theta_phi", 3)
    sig = ca.SX.sym("sigma", 3)
    T = kin.axis_from_angles(ax[0], ax[1])
    S = kin.axis_from_angles(ax[2], ax[3])
    R_model = kin.foot_rotation(T, S, q[0], q[1])
    R_meas = kin.platform_rotation(meas[0], meas[1], meas[2])
    delta = kin.rotation_error(R_meas, R_model)
    if estimator == "ml":
        E = kin.encoder_directions(meas[0], meas[1], meas[2])
        eps = ca.solve(E, delta)  # reading errors (rad) that explain the rotation error
        r = eps / sig
    elif estimator == "paper":
        sr = ca.sqrt(ca.sumsqr(sig) / 3)
        r = delta / sr
    else:
        raise ValueError(estimator)
    return ca.Function(f"rot_res_{estimator}", [ax, q, meas, sig], [r], ["axes", "q", "meas", "sigma"], ["r"])


@lru_cache(maxsize=None)
def position_residual() -> ca.Function:
    """``r(axes, ab, lengths[9], P_meas[3], sigma_p) → 3-vector`` whitened heel residual (eq. 11)."""
    ax = ca.SX.sym("axes", 4)
    q = ca.SX.sym("alpha_beta", 2)
    L = ca.SX.sym("ab_bc_cP", 9)
    P = ca.SX.sym("P", 3)
    sp = ca.SX.sym("sigma_p")
    T = kin.axis_from_angles(ax[0], ax[1])
    S = kin.axis_from_angles(ax[2], ax[3])
    pred = kin.heel_position(T, S, q[0], q[1], L[0:3], L[3:6], L[6:9])
    return ca.Function("pos_res", [ax, q, L, P, sp], [(P - pred) / sp])


def _axis_with_derivatives(z: float, y: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``axis_from_angles(z, y)`` and its derivatives by z and by y (each perpendicular to it)."""
    cz, sz, cy, sy = np.cos(z), np.sin(z), np.cos(y), np.sin(y)
    return (np.array([cz * cy, sz, -cz * sy]), np.array([-sz * cy, cz, sz * sy]), np.array([-cz * sy, 0.0, -cz * cy]))


def _rotations(u: np.ndarray, angle: np.ndarray) -> np.ndarray:
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    a = np.asarray(angle, float)[:, None, None]
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)


def data_matrices(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_meas, W), each (n, 3, 3), from the per-sample data (≥ 18, n) of :func:`identification.nlp.pack_parameters`."""
    n = D.shape[1]
    return (D[0:9].T.reshape(n, 3, 3).transpose(0, 2, 1), D[9:18].T.reshape(n, 3, 3).transpose(0, 2, 1))


def orientation_blocks(axes_rad: np.ndarray, q: np.ndarray, R_meas: np.ndarray, W: np.ndarray, estimator: str,
                       objective: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals and Jacobian blocks of every row of an orientation-only fit, as arrays.

    The same residuals as the CasADi functions of this module (``objective=False``: the whitened
    rotation error ``W·δ`` of :func:`sample_residual_jacobians`; ``True``: the residual whose ½|r|²
    is the objective, :func:`sample_objective_jacobians`), with their exact Jacobians in closed
    form: every derivative of the model orientation ``R_F = R(T, α)R(S, β)`` is a small rotation
    ``dR_F = [ω]×R_F`` (ω = T for α, R(T, α)S for β, ``sin α·dT + (1 − cos α)·T×dT`` for a change
    dT of the axis), and ``dδ = −½(tr E·I − Eᵀ)ω`` with ``E = R_meas·R_Fᵀ``. ``axes_rad`` (4,),
    ``q`` (n, 2), ``R_meas`` and ``W`` (n, 3, 3). Returns r (n, m), ∂r/∂axes (n, m, 4), ∂r/∂q (n, m, 2)."""
    T, dTz, dTy = _axis_with_derivatives(axes_rad[0], axes_rad[1])
    S, dSz, dSy = _axis_with_derivatives(axes_rad[2], axes_rad[3])
    a, b = q[:, 0], q[:, 1]
    RT = _rotations(T, a)
    RF = RT @ _rotations(S, b)
    n = len(q)
    om = np.empty((n, 3, 6))                                          # ω of θz, θy, φz, φy, α, β
    for k, dT in ((0, dTz), (1, dTy)):
        om[:, :, k] = np.sin(a)[:, None] * dT + (1.0 - np.cos(a))[:, None] * np.cross(T, dT)
    for k, dS in ((2, dSz), (3, dSy)):
        om[:, :, k] = np.einsum("nij,nj->ni", RT, np.sin(b)[:, None] * dS + (1.0 - np.cos(b))[:, None] * np.cross(S, dS))
    om[:, :, 4] = T
    om[:, :, 5] = RT @ S
    if objective and estimator == "paper":
        c = np.sqrt(np.einsum("nij,nij->n", W, W) / 3.0) / np.sqrt(2.0)  # W = I/σ_r
        r = c[:, None] * (R_meas - RF).transpose(0, 2, 1).reshape(n, 9)  # column-major vec, as CasADi's
        cols = RF.transpose(0, 2, 1)                                    # (n, column j, 3)
        J = -c[:, None, None] * np.cross(om.transpose(0, 2, 1)[:, :, None, :], cols[:, None, :, :]).reshape(n, 6, 9)
        J = J.transpose(0, 2, 1)
    else:
        E = R_meas @ RF.transpose(0, 2, 1)
        delta = 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], axis=1)
        M = 0.5 * (E.transpose(0, 2, 1) - np.trace(E, axis1=1, axis2=2)[:, None, None] * np.eye(3))
        r = np.einsum("nij,nj->ni", W, delta)
        J = W @ M @ om
    return r, J[:, :, :4], J[:, :, 4:]


# --- one sample's whole contribution, for the structured (block-arrow) NLP --------------------
#
# The unknowns split into *shared* ones s (the four axis angles, plus ab, bc, cP with positions)
# and each sample's own q_i = (α_i, β_i). Everything that depends on the data only is computed
# once outside the NLP and passed in as the sample's data vector
#     d_i = [vec(R_Pi) (9), vec(W_i) (9) [, P_i (3)]]
# where R_Pi is the measured platform orientation and W_i the whitening matrix of the rotation
# error: ``W = diag(1/σ)·E⁻¹`` for ``ml`` (reading errors per encoder resolution) and ``I/σ_r`` for
# ``paper``. That keeps each sample's expression small (no trigonometry of the data, no symbolic
# 3×3 solve), which is what makes 10,000 samples cheap. ``w`` is the heel σ (mm).

def shared_size(positions: bool) -> int:
    return 13 if positions else 4


def data_size(positions: bool) -> int:
    return 21 if positions else 18


def whitening(meas_rad: np.ndarray, sigma_rad: np.ndarray, estimator: str) -> np.ndarray:
    """(n, 3, 3) whitening matrices W_i of the rotation error (see the comment above)."""

    n = len(meas_rad)
    if estimator == "paper":
        sr = float(np.sqrt(np.sum(np.asarray(sigma_rad) ** 2) / 3))
        return np.repeat(np.eye(3)[None] / sr, n, axis=0)
    psi, th = meas_rad[:, 0], meas_rad[:, 1]
    E = np.zeros((n, 3, 3))
    E[:, 0, 1], E[:, 0, 2] = np.cos(psi), -np.sin(psi) * np.cos(th)
    E[:, 1, 1], E[:, 1, 2] = np.sin(psi), np.cos(psi) * np.cos(th)
    E[:, 2, 0], E[:, 2, 2] = 1.0, np.sin(th)
    return np.linalg.inv(E) / np.asarray(sigma_rad)[None, :, None]


def _sample_parts(positions: bool):
    k = shared_size(positions)
    s, q = ca.SX.sym("s", k), ca.SX.sym("q", 2)
    d, w = ca.SX.sym("d", data_size(positions)), ca.SX.sym("w")
    T = kin.axis_from_angles(s[0], s[1])
    S = kin.axis_from_angles(s[2], s[3])
    R_model = kin.foot_rotation(T, S, q[0], q[1])
    R_meas = ca.reshape(d[0:9], 3, 3)
    W = ca.reshape(d[9:18], 3, 3)
    r_rot = ca.mtimes(W, kin.rotation_error(R_meas, R_model))
    r_pos = None
    if positions:
        r_pos = (d[18:21] - kin.heel_position(T, S, q[0], q[1], s[4:7], s[7:10], s[10:13])) / w
    return s, q, d, w, R_model, R_meas, W, r_rot, r_pos


@lru_cache(maxsize=None)
def sample_residual_jacobians(estimator: str, positions: bool) -> ca.Function:
    """``(r, ∂r/∂s, ∂r/∂q)`` of one sample."""
    s, q, d, w, _, _, _, r_rot, r_pos = _sample_parts(positions)
    r = ca.vertcat(r_rot, r_pos) if positions else r_rot
    return ca.Function(f"sample_res_jac_{int(positions)}", [s, q, d, w],
                       [r, ca.densify(ca.jacobian(r, s)), ca.densify(ca.jacobian(r, q))])


def _objective_residual(estimator: str, positions: bool):
    """The residual whose ½|·|² is one sample's objective term.

    ``paper``: the nine entries of ``(R_P − R_F)/(√2 σ_r)``, so ½|r|² = ‖R_P − R_F‖_F²/(4σ_r²) (eq. 9);
    ``ml``: ``W δ``. Plus the heel residual (eq. 11) with positions.
    """
    s, q, d, w, R_model, R_meas, W, r_rot, r_pos = _sample_parts(positions)
    if estimator == "paper":
        inv_sr = ca.sqrt(ca.sumsqr(W) / 3)  # W = I/σ_r
        r = ca.vec(R_meas - R_model) * inv_sr / ca.sqrt(2)
    else:
        r = r_rot
    if positions:
        r = ca.vertcat(r, r_pos)
    return s, q, d, w, r


@lru_cache(maxsize=None)
def sample_objective_residual(estimator: str, positions: bool) -> ca.Function:
    """The residual whose ½|r|² is one sample's objective term (see :func:`_objective_residual`)."""
    s, q, d, w, r = _objective_residual(estimator, positions)
    return ca.Function(f"sample_obj_res_{estimator}_{int(positions)}", [s, q, d, w], [r])


@lru_cache(maxsize=None)
def sample_objective_jacobians(estimator: str, positions: bool) -> ca.Function:
    """``(r, ∂r/∂s, ∂r/∂q)`` of the residual whose ½|r|² is one sample's objective term."""
    s, q, d, w, r = _objective_residual(estimator, positions)
    return ca.Function(f"sample_obj_jac_{estimator}_{int(positions)}", [s, q, d, w],
                       [r, ca.densify(ca.jacobian(r, s)), ca.densify(ca.jacobian(r, q))])


@lru_cache(maxsize=None)
def sample_objective(estimator: str, positions: bool) -> ca.Function:
    """One sample's objective term ½|r|² (see :func:`_objective_residual`)."""
    s, q, d, w, r = _objective_residual(estimator, positions)
    return ca.Function(f"sample_obj_{estimator}_{int(positions)}", [s, q, d, w], [0.5 * ca.sumsqr(r)])


@lru_cache(maxsize=None)
def sample_gradient(estimator: str, positions: bool) -> ca.Function:
    """Exact gradient ``(Jₛᵀr, J_qᵀr)`` of one sample's term."""
    s, q, d, w, r = _objective_residual(estimator, positions)
    g = ca.gradient(0.5 * ca.sumsqr(r), ca.vertcat(s, q))  # reverse mode: one sweep
    k = s.numel()
    return ca.Function(f"sample_grad_{estimator}_{int(positions)}", [s, q, d, w], [g[:k], g[k:]])


@lru_cache(maxsize=None)
def sample_hessian(estimator: str, positions: bool) -> ca.Function:
    """Gauss-Newton Hessian blocks ``(JₛᵀJₛ, JₛᵀJ_q, J_qᵀJ_q)`` of one sample's term.

    The objective is a sum of squares whose residuals are at the level of the encoder noise, so
    the neglected second-order term is tiny and Ipopt converges in the same iterations as with
    the exact Hessian, at a fraction of the cost per iteration.
    """
    s, q, d, w, r = _objective_residual(estimator, positions)
    Js, Jq = ca.densify(ca.jacobian(r, s)), ca.densify(ca.jacobian(r, q))
    return ca.Function(f"sample_gn_{estimator}_{int(positions)}", [s, q, d, w],
                       [ca.mtimes(Js.T, Js), ca.mtimes(Js.T, Jq), ca.mtimes(Jq.T, Jq)])
