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
def rotation_objective(estimator: str) -> ca.Function:
    """``f(axes, ab, meas, sigma) → scalar``: the term Ipopt minimises for one sample.

    For ``paper`` this is the paper's Frobenius term ``‖R_P − R_F‖_F² / (4σ_r²)``; for ``ml`` it is
    ``½|r|²`` of :func:`rotation_residual`.
    """
    ax = ca.SX.sym("axes", 4)
    q = ca.SX.sym("alpha_beta", 2)
    meas = ca.SX.sym("psi_theta_phi", 3)
    sig = ca.SX.sym("sigma", 3)
    if estimator == "paper":
        T = kin.axis_from_angles(ax[0], ax[1])
        S = kin.axis_from_angles(ax[2], ax[3])
        D = kin.platform_rotation(meas[0], meas[1], meas[2]) - kin.foot_rotation(T, S, q[0], q[1])
        f = ca.sumsqr(D) / (4 * ca.sumsqr(sig) / 3)
    else:
        f = 0.5 * ca.sumsqr(rotation_residual(estimator)(ax, q, meas, sig))
    return ca.Function(f"rot_obj_{estimator}", [ax, q, meas, sig], [f])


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
