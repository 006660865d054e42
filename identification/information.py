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
from identification.nlp import NlpLayout, parameter_span, sample_data, shared_indices
from identification.residuals import (data_matrices, data_size, orientation_blocks, rotation_residual,
                                      sample_residual_jacobians)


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


def _group_index(groups: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(labels, group index of each sample, first sample of each group)."""
    lab, first, idx = np.unique(np.asarray(groups), return_index=True, return_inverse=True)
    return lab, idx.ravel(), first


def repeat_groups(readings: np.ndarray, acquisition: np.ndarray | None = None) -> np.ndarray:
    """(n,) group label per sample: samples of one acquisition whose gimbal readings (ψ, θ) are
    identical are revisits of one pose (a rig reads a revisited pose with the same counts)."""
    r = np.round(np.asarray(readings, float)[:, :2], 9)
    a = np.zeros(len(r)) if acquisition is None else np.asarray(acquisition, float)
    return np.unique(np.column_stack([r, a]), axis=0, return_inverse=True)[1].ravel()


@lru_cache(maxsize=4)
def measurement_jacobian(estimator: str) -> ca.Function:
    """``(axes, q, meas, sigma) → ∂r/∂meas`` (3×3) of one sample's whitened orientation residual:
    how a shift of the readings moves the residual (used for reading offsets estimated as shared
    unknowns, e.g. the servo's rest offset of :mod:`identification.fit`)."""
    ax, q, m, sg = ca.SX.sym("a", 4), ca.SX.sym("q", 2), ca.SX.sym("m", 3), ca.SX.sym("s", 3)
    r = rotation_residual(estimator)(ax, q, m, sg)
    return ca.Function(f"meas_jac_{estimator}", [ax, q, m, sg], [ca.densify(ca.jacobian(r, m))])


def covariance(x: np.ndarray, p: np.ndarray, lay: NlpLayout, estimator: str, meas_rad: np.ndarray,
               sigma_rad: np.ndarray, scale_by_residual: bool = True, extra_jac: np.ndarray | None = None,
               extra_prior: tuple[np.ndarray, np.ndarray] | None = None, groups: np.ndarray | None = None,
               variance_terms: bool = False) -> dict:
    """Covariance of the shared unknowns (axis angles first, then ab, bc, cP), in O(n).

    The Jacobian is block-arrow: sample i's residual r_i depends on the shared s and its own q_i.
    With Aᵢ = ∂rᵢ/∂s, Bᵢ = ∂rᵢ/∂qᵢ, the nuisance q_i are eliminated exactly by the Schur complement
    ``S = Σ AᵢᵀAᵢ − AᵢᵀBᵢ(BᵢᵀBᵢ)⁻¹BᵢᵀAᵢ`` (the information about s that survives not knowing the
    α_i, β_i). ML: ``Cov = max(1, χ²/dof)·S⁻¹``. Paper's estimator: ``Cov = ŝ²·S⁻¹(Σ GᵢΩᵢGᵢᵀ)S⁻¹`` with
    ``Gᵢ = Aᵢᵀ − AᵢᵀBᵢ(BᵢᵀBᵢ)⁻¹Bᵢᵀ`` and Ωᵢ the residual covariance the encoder model implies;
    ŝ² is the residual variance, unbiased for either estimator (``E[rᵀr] = s²·tr((I − P)Ω)``).
    The two gauge freedoms of the hinge points make S singular; its pseudo-inverse gives the
    (unique) covariance of every estimable quantity, the axes included.

    ``extra_jac`` (n, 3, e): ∂r_i/∂u of the orientation residuals for e further shared unknowns u
    (appended after the others in ``cov``; e.g. the per-gimbal rest offsets). They count in the
    degrees of freedom and the axes' covariance is marginalised over them. Also returned: the
    Gauss-Newton step of the shared unknowns with the α_i, β_i eliminated (``step_shared``) and
    the leverage of each residual entry (``leverage``, diagonal of the hat matrix, (n, m)), for
    variance-component estimates. ``extra_prior = (u − u₀, sd)``: a Gaussian prior on those
    unknowns, counted as e pseudo-observations (information 1/sd², residual (u − u₀)/sd).

    ``groups`` (n,) labels: samples with one label are revisits of one pose whose reading errors
    repeat (a servo comes back to rest where it rested before, the platform to the same yaw), not
    independent draws.
    The estimate is then a sum over groups of m identical terms, and its covariance the sandwich
    ``S⁻¹(Σ_g (Σ_{i∈g} Gᵢ)Ωᵢ(Σ_{i∈g} Gᵢ)ᵀ + prior)S⁻¹`` (correlation 1 within a group; a
    conservative figure where the repeats differ a little). Without repeats this is the formula
    above.

    ``variance_terms``: also return ``residual_expectation`` (see :func:`residual_expectation`), what
    each reading's error variance contributes to the expected squared residuals, for estimating
    an error variance in one step rather than by a slow fixed-point iteration.
    """
    n = lay.n
    s_idx = shared_indices(lay)
    k = len(s_idx)
    Dfull = sample_data(p, n)
    D = Dfull[: data_size(lay.positions)]
    Q = x[lay.joint()].reshape(n, 2).T
    m = 6 if lay.positions else 3
    if lay.positions:
        F = sample_residual_jacobians(estimator, lay.positions).map(n, "serial")
        r_all, Js_all, Jq_all = F(x[s_idx], Q, D, float(p[parameter_span(n, "sigma_p")][0]))
        r = np.asarray(r_all).T                                          # (n, m)
        A = np.asarray(Js_all).reshape(m, n, k).transpose(1, 0, 2)       # (n, m, k)
        B = np.asarray(Jq_all).reshape(m, n, 2).transpose(1, 0, 2)       # (n, m, 2)
    else:
        r, A, B = orientation_blocks(x[:4], Q.T, *data_matrices(D), estimator)
    if extra_jac is not None:
        Ax = np.zeros((n, m, extra_jac.shape[2]))
        Ax[:, :3, :] = extra_jac
        A = np.concatenate([A, Ax], axis=2)
        k += extra_jac.shape[2]
    Om = np.zeros((n, m, m))
    Om[:, :3, :3] = np.array(residual_covariance_blocks(meas_rad, sigma_rad, estimator))
    if lay.positions:
        Om[:, 3:, 3:] = np.eye(3)
    Hqq = np.einsum("nmi,nmj->nij", B, B)
    Hqq_inv = np.linalg.pinv(Hqq)
    Hsq = np.einsum("nmi,nmj->nij", A, B)                             # (n, k, 2)
    C = Hsq @ Hqq_inv                                                 # (n, k, 2)
    G = A.transpose(0, 2, 1) - C @ B.transpose(0, 2, 1)               # (n, k, m)
    S = np.einsum("nkm,nmj->kj", G, A)                                # Σ Gᵢ Aᵢ = Schur complement
    S = 0.5 * (S + S.T)
    grad_s = np.einsum("nkm,nm->k", G, r)
    prior_chi2, n_prior = 0.0, 0
    if extra_prior is not None:
        du, psd = (np.asarray(v, float) for v in extra_prior)
        e = len(du)
        S[k - e:, k - e:] += np.diag(1.0 / psd ** 2)
        grad_s[k - e:] += du / psd ** 2
        prior_chi2, n_prior = float(np.sum((du / psd) ** 2)), e
    w, V = np.linalg.eigh(S)
    tol = max(w.max(), 1e-300) * 1e-11
    good = w > tol
    S_pinv = (V[:, good] / w[good]) @ V[:, good].T
    step_shared = -S_pinv @ grad_s
    leverage = (np.einsum("nmi,nij,nmj->nm", B, Hqq_inv, B)
                + np.einsum("nkm,kj,njm->nm", G, S_pinv, G))
    def expected_sq(Oblocks: np.ndarray) -> float:
        return expected_squared_residual(B, Hqq_inv, G, S_pinv, Oblocks)

    expect = None
    if variance_terms and estimator == "ml":
        P_prior = None if extra_prior is None else np.diag(1.0 / np.asarray(extra_prior[1], float) ** 2)
        expect = residual_expectation(B, Hqq_inv, G, S_pinv, P_prior)
    elif variance_terms:
        # paper's estimator: an orthogonal projection of its (equal-weight) residual, so
        # E[rᵀr] = tr((I − P)Ω), linear in each reading's variance; per reading c, Ω_c = the blocks
        # with that reading's variance alone (others 0), normalised as the fit's are
        sr2 = float(np.sum(sigma_rad ** 2) / 3)
        per = []
        for c in range(3):
            Oc = np.zeros((n, m, m))
            for i, (psi, th, ph) in enumerate(meas_rad):
                E = kin.encoder_directions(psi, th, ph)
                Oc[i, :3, :3] = np.outer(E[:, c], E[:, c]) / sr2
            per.append(expected_sq(Oc))
        heel = np.zeros_like(Om)
        heel[:, 3:, 3:] = Om[:, 3:, 3:]
        expect = {"paper_per_variance": np.array(per), "paper_sum_r2": float(np.sum(r * r)),
                  "paper_other": expected_sq(heel) if lay.positions else 0.0}
    Om_inv = np.linalg.inv(Om)
    chi2 = float(np.einsum("ni,nij,nj->", r, Om_inv, r)) + prior_chi2
    n_par = k + 2 * n - (2 if lay.positions else 0)
    dof = m * n + n_prior - n_par
    repeats = groups is not None and len(np.unique(groups)) < n
    if repeats or estimator != "ml":      # the sandwich's middle: the variance of the summed scores
        if repeats:
            lab, idx, first = _group_index(groups)
            Gsum = np.zeros((len(lab), k, m))
            np.add.at(Gsum, idx, G)
            M = np.einsum("gkm,gml,gjl->kj", Gsum, Om[first], Gsum)
        else:
            M = np.einsum("nkm,nml,njl->kj", G, Om, G)
        if extra_prior is not None:
            e = len(extra_prior[0])
            M[k - e:, k - e:] += np.diag(1.0 / np.asarray(extra_prior[1], float) ** 2)
    if estimator == "ml":
        # scaled up when the data misfit more than the encoder model says (χ²/dof > 1), never down: with
        # a handful of degrees of freedom χ²/dof < 1 is mostly chance (or a spread estimate on the
        # safe side), and shrinking the sd by it would make the cones too narrow (the Birge ratio /
        # PDG scale-factor convention)
        ratio = chi2 / dof if dof > 0 else 1.0
        s2 = max(1.0, ratio) if scale_by_residual else 1.0
        cov = S_pinv @ M @ S_pinv if repeats else S_pinv
    else:
        cov = S_pinv @ M @ S_pinv
        expected = expected_sq(Om)
        s2 = float(np.sum(r * r)) / expected if (scale_by_residual and expected > 0) else 1.0
        ratio = s2
    cov = s2 * cov
    ax_cov = S_pinv[:4, :4]
    try:
        min_info = float(np.linalg.eigvalsh(np.linalg.inv(ax_cov))[0]) if np.all(np.isfinite(ax_cov)) else 0.0
    except np.linalg.LinAlgError:
        min_info = 0.0
    return {"cov": cov, "chi2": chi2, "dof": dof, "s2": s2, "residual_ratio": ratio, "residual_rot": r[:, :3],
            "residual_pos": r[:, 3:] if lay.positions else None, "min_axis_information": min_info,
            "rank_deficit": int(np.sum(~good)) - (2 if lay.positions else 0),
            "step_shared": step_shared, "leverage": leverage, "residual_expectation": expect}


def expected_squared_residual(B: np.ndarray, Hqq_inv: np.ndarray, G: np.ndarray, S_pinv: np.ndarray,
                               Oblocks: np.ndarray) -> float:
    """E[rᵀr] of the residual of an unweighted block-arrow least-squares fit when the readings'
    errors have covariance blocks ``Oblocks`` (n, m, m): tr((I − P)Ω), P the fit's orthogonal
    projection (the paper's estimator: its ŝ², and the moment equation of its rest spread)."""
    return float(np.trace(Oblocks.sum(axis=0))
                 - np.einsum("kj,njm,nmk->", S_pinv, G @ Oblocks, G.transpose(0, 2, 1))
                 - np.einsum("nmi,nij,nlj,nlm->", B, Hqq_inv, B, Oblocks))


def residual_expectation(B: np.ndarray, Hqq_inv: np.ndarray, G: np.ndarray, S_pinv: np.ndarray,
                          P_prior: np.ndarray | None) -> dict:
    """Expected squared whitened residuals when the readings' true error variances differ from the
    weights used: ``E[Σᵢ r_ig²] = Σ_c T[g, c]·d_c + t_prior[g]`` with d_c = σ_true,c²/σ_used,c² for
    residual entry c (linearised model, readings independent, prior pseudo-observations at d = 1).

    Why: a variance component (the gimbals' rest spread) estimated by the fixed point
    σ² ← σ²·Σr²/Σ(1 − h) converges at the rate of the *other* errors' share of the residual: with
    the platform's quantisation dominating, so it converges slowly and stops unconverged. Solving ``E[Σr_g²] = Σr_g²`` for σ_true² with these
    coefficients (MINQUE / REML's moment equation) is exact for the linear model at the current
    weights, so two or three re-weightings converge. With all d = 1, Σ_c T[g, c] + t_prior[g]
    equals Σᵢ(1 − h_ig) (tested).

    r = (I − H)ε with H = P_B + Gᵀ S⁺ G (block-arrow hat matrix), so per sample i
    ``E[rᵢrᵢᵀ] = QᵢDᵢQᵢ − QᵢDᵢKᵢ − KᵢDᵢQᵢ + Gᵢᵀ S⁺ (Σⱼ GⱼDⱼGⱼᵀ + P) S⁺ Gᵢ`` with
    Qᵢ = I − Bᵢ(BᵢᵀBᵢ)⁻¹Bᵢᵀ and Kᵢ = GᵢᵀS⁺Gᵢ."""
    m = B.shape[1]
    Q = np.eye(m)[None] - np.einsum("nmi,nij,nlj->nml", B, Hqq_inv, B)           # (n, m, m)
    K = np.einsum("nkg,kj,njc->ngc", G, S_pinv, G)                               # (n, m, m)
    T = np.einsum("ngc,ngc->gc", Q, Q) - 2.0 * np.einsum("ngc,ncg->gc", Q, K)
    Mc = np.einsum("nkc,njc->ckj", G, G)                                         # Σᵢ Gᵢ[:, c] Gᵢ[:, c]ᵀ
    SMS = np.einsum("ab,cbd,de->cae", S_pinv, Mc, S_pinv)                        # S⁺ M_c S⁺
    T += np.einsum("cab,gba->gc", SMS, Mc)                                       # tr(S⁺M_cS⁺ M_g)
    t_prior = np.zeros(m)
    if P_prior is not None:
        e = P_prior.shape[0]
        Pf = np.zeros_like(S_pinv)
        Pf[-e:, -e:] = P_prior
        t_prior = np.einsum("ab,bd,gda->g", S_pinv @ Pf, S_pinv, Mc)
    return {"T": T, "t_prior": t_prior}
