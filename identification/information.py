"""Gauss-Newton information, covariance of the axes, and confidence cones.

The whitened residual vector ``r(x)`` stacks every sample's orientation residual (and heel
residual). Its Jacobian ``J`` at the solution gives the Gauss-Newton information ``JᵀJ``; with the
residual variance ``ŝ² = χ²/(m − p)`` it gives the covariance of all unknowns. The axis angles'
block of that covariance (the α_i, β_i nuisance parameters are marginalised exactly by taking the
block of the full inverse) is mapped to the tangent plane of each axis direction: ``sd_deg`` is
the RMS angle between true and estimated axis, ``ci95_deg`` the half-angle of the cone that holds
the true axis with 95 % probability.

When the estimator is not the maximum-likelihood one (the paper's equal-weight Frobenius
objective), the sandwich form ``H⁻¹ JᵀΩJ H⁻¹`` is used with Ω the covariance the encoder model
implies for the residuals, so the reported uncertainty stays honest. Evaluated at the true
parameters with ŝ = 1 and the ML residual, the same code gives the Cramér-Rao bound.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from ankle_ocp import kinematics as kin
from identification.nlp import NlpLayout
from identification.residuals import position_residual, rotation_residual


@lru_cache(maxsize=32)
def residual_jacobian(n: int, positions: bool, estimator: str) -> ca.Function:
    """``(x, p) → (r, J)`` for the stacked whitened residual (aux lengths excluded)."""
    lay = NlpLayout(n, positions)
    x = ca.SX.sym("x", lay.n_x)
    p = ca.SX.sym("p", 6 * n + 5)
    meas = ca.reshape(p[0:3 * n], 3, n)
    sig = p[3 * n:3 * n + 3]
    q = ca.reshape(x[lay.joint()], 2, n)
    ax = x[lay.axes()]
    parts = [ca.vec(rotation_residual(estimator).map(n)(ax, q, meas, sig))]
    if positions:
        P_meas = ca.reshape(p[3 * n + 3:6 * n + 3], 3, n)
        parts.append(ca.vec(position_residual().map(n)(ax, q, x[lay.lengths()], P_meas, p[6 * n + 3])))
    r = ca.vertcat(*parts)
    return ca.Function("res_jac", [x, p], [r, ca.jacobian(r, x)])


def residual_covariance_blocks(meas_rad: np.ndarray, sigma_rad: np.ndarray, estimator: str) -> list[np.ndarray]:
    """Ω_i: covariance of each sample's whitened orientation residual under the encoder model."""
    if estimator == "ml":
        return [np.eye(3)] * len(meas_rad)
    sr2 = float(np.sum(sigma_rad ** 2) / 3)
    out = []
    for psi, th, ph in meas_rad:
        E = kin.encoder_directions(psi, th, ph)
        out.append(E @ np.diag(sigma_rad ** 2) @ E.T / sr2)
    return out


@dataclass
class AxisUncertainty:
    sd_deg: float
    ci95_deg: float
    tangent_cov_rad2: np.ndarray  # 3×3 (rank 2) covariance of the axis direction


def cone_quantile(cov2: np.ndarray, prob: float = 0.95) -> float:
    """Radius r with P(|x| ≤ r) = prob for x ~ N(0, cov2) in 2-D (exact, by 1-D quadrature)."""
    lam = np.sort(np.clip(np.linalg.eigvalsh(cov2), 0.0, None))
    if lam[-1] <= 0:
        return 0.0
    a, b = math.sqrt(lam[1]), math.sqrt(max(lam[0], 1e-30 * lam[1]))
    # polar coordinates: P(|x| ≤ r) = 1/(2π a b) ∫ ρ(t)² (1 − exp(−r²/(2 ρ(t)²))) dt, ρ² = (cos²t/a² + sin²t/b²)⁻¹
    t = np.linspace(0, 2 * np.pi, 721)[:-1]
    rho2 = 1.0 / (np.cos(t) ** 2 / a ** 2 + np.sin(t) ** 2 / b ** 2)

    def cdf(r: float) -> float:
        return float(np.mean(rho2 * (1.0 - np.exp(-r * r / (2 * rho2)))) / (a * b))

    lo, hi = 0.0, 10 * a
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < prob else (lo, mid)
    return 0.5 * (lo + hi)


def axis_uncertainty(angles_rad: tuple[float, float], cov2: np.ndarray) -> AxisUncertainty:
    """Map the 2×2 covariance of (elevation, azimuth) to the axis direction's tangent plane."""
    z, y = angles_rad
    dz = np.array([-math.sin(z) * math.cos(y), math.cos(z), math.sin(z) * math.sin(y)])
    dy = np.array([-math.cos(z) * math.sin(y), 0.0, -math.cos(z) * math.cos(y)])
    J = np.column_stack([dz, dy])
    C3 = J @ cov2 @ J.T
    # 2-D covariance in an orthonormal tangent basis
    e1 = dz / np.linalg.norm(dz)
    e2 = dy / max(np.linalg.norm(dy), 1e-12)
    B = np.column_stack([e1, e2])
    C2 = B.T @ C3 @ B
    return AxisUncertainty(math.degrees(math.sqrt(max(np.trace(C3), 0.0))),
                           math.degrees(cone_quantile(C2)), C3)


def covariance(x: np.ndarray, p: np.ndarray, lay: NlpLayout, estimator: str, meas_rad: np.ndarray,
               sigma_rad: np.ndarray, scale_by_residual: bool = True) -> dict:
    """Covariance of all unknowns (deg-free, radians and mm), χ², dof and the residual variance."""
    r, J = residual_jacobian(lay.n, lay.positions, estimator)(x, p)
    r, J = np.asarray(r).ravel(), np.asarray(J.full() if hasattr(J, "full") else J)
    keep = np.ones(lay.n_x, bool)
    if lay.positions:
        keep[lay.aux()] = False
    J = J[:, keep]
    n = lay.n
    omega = residual_covariance_blocks(meas_rad, sigma_rad, estimator)
    # χ² with the residual whitened by its model covariance (reported, and used for ML)
    rr = r[:3 * n].reshape(n, 3)
    chi2 = float(sum(ri @ np.linalg.solve(Oi, ri) for ri, Oi in zip(rr, omega)))
    if lay.positions:
        chi2 += float(r[3 * n:] @ r[3 * n:])
    m = r.size
    n_par = 4 + 2 * n + (9 - 2 if lay.positions else 0)  # two gauge freedoms of the hinge points
    dof = m - n_par
    H = J.T @ J
    w, V = np.linalg.eigh(H)
    tol = w.max() * 1e-12 if w.size else 0.0
    inv_w = np.where(w > tol, 1.0 / np.where(w > tol, w, 1.0), 0.0)
    H_inv = (V * inv_w) @ V.T
    if estimator == "ml":
        s2 = chi2 / dof if (scale_by_residual and dof > 0) else 1.0
        cov = H_inv
    else:
        Om = np.eye(m)
        for i, Oi in enumerate(omega):
            Om[i * 3:(i + 1) * 3, i * 3:(i + 1) * 3] = Oi
        JOJ = J.T @ Om @ J
        # unbiased scale of Ω from the unweighted residual: E[rᵀr] = s²·tr((I − P)Ω), P the hat matrix
        expected = float(np.trace(Om) - np.trace(H_inv @ JOJ))
        s2 = float(r @ r) / expected if (scale_by_residual and expected > 0) else 1.0
        cov = H_inv @ JOJ @ H_inv
    cov = s2 * cov
    full = np.zeros((lay.n_x, lay.n_x))
    full[np.ix_(keep, keep)] = cov
    min_eig_axes = float(np.linalg.eigvalsh(np.linalg.pinv(H_inv[:4, :4]))[0]) if np.all(np.isfinite(H_inv[:4, :4])) else 0.0
    return {"cov": full, "chi2": chi2, "dof": dof, "s2": s2, "residual": r, "min_axis_information": min_eig_axes,
            "rank_deficit": int(np.sum(w <= tol)) - (2 if lay.positions else 0)}
