"""Research-only analysis of the excitation design, used by the benchmarks (not part of the product).

Built on the product's bound (:mod:`identification.fisher`) and design (:mod:`identification.design`):

* :func:`reading_influence`, :func:`rest_prior_pull`, :func:`axis_errors_deg` — linearised ML: how a
  fixed reading error or a shifted rest-offset prior moves the identified axes (a bias the bound
  does not contain);
* :func:`crb_sessions`, :func:`crb_at_rest_offsets` — the bound of several sessions identified
  together, and the bound for one rig whose rest offsets are fixed rather than drawn from the prior;
* :func:`paper_estimator_sd`, :func:`expected_crb` — the paper estimator's predicted error and the
  bound averaged over the prior population;
* :func:`fill_duration`, :func:`largest_grid` — the reference patterns at a given acquisition time.

Checked by ``benchmarks/checks`` (``make benchmarks-check``).
"""
from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from ankle_ocp import kinematics as kin
from ankle_ocp.chain import ChainError
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.errors import SolverFailure
from ankle_ocp.formats.pattern import grid_pattern
from ankle_ocp.limits import RigLimits
from identification.tour import SETTLE_S, schedule
from identification.fisher import (DEFAULT_PRIOR, REST_PRIOR, AxisPrior, Bound, axis_variances, chain_states, crb,
                                   information, joint_information, pose_signs, rest_prior_information,
                                   uses_rest_offsets)
from identification.information import measurement_jacobian
from identification.residuals import rotation_residual


@lru_cache(maxsize=None)
def sample_jacobians(estimator: str = "ml") -> ca.Function:
    """``(axes, q, meas, sigma) → (A 3×4, B 3×2)``: per-sample Jacobians of a whitened residual."""
    ax = ca.SX.sym("axes", 4)
    q = ca.SX.sym("q", 2)
    meas = ca.SX.sym("meas", 3)
    sig = ca.SX.sym("sigma", 3)
    r = rotation_residual(estimator)(ax, q, meas, sig)
    return ca.Function(f"sample_jacobians_{estimator}", [ax, q, meas, sig], [ca.jacobian(r, ax), ca.jacobian(r, q)])


def _linearised_ml(axes_deg, pattern_deg: np.ndarray, enc: EncoderModel, rest_prior_sd_counts,
                   sessions: np.ndarray | None = None) -> tuple:
    """(H, JᵀM, k) of ML linearised at the truth: H = JᵀJ + P over (axes, [δ per session], α_i, β_i)
    (k shared unknowns first), JᵀM (k + 2n, n, 3) how the readings enter the normal equations.
    ``sessions`` ((n,) 0, 1, ...): the acquisition of each sample, each with its own δ pair and prior
    (several sessions identified together, as ``identify FIRST.csv SECOND.csv``)."""
    P = np.asarray(pattern_deg, float).reshape(-1, 2)
    n = len(P)
    ses = np.zeros(n, int) if sessions is None else np.asarray(sessions, int).reshape(n)
    m = int(ses.max()) + 1
    st = chain_states(axes_deg, P)
    ax = np.radians(axes_deg)
    meas = np.column_stack([np.radians(P), st[:, 2]])
    sig = np.radians(enc.sigma_deg())

    A, B = (np.asarray(m).reshape(3, n, -1).transpose(1, 0, 2)
            for m in sample_jacobians("ml").map(n)(ax, st[:, :2].T, meas.T, sig))
    M = np.asarray(measurement_jacobian("ml").map(n)(ax, st[:, :2].T, meas.T, sig)).reshape(3, n, 3).transpose(1, 0, 2)
    rest = uses_rest_offsets(enc)
    k = 4 + 2 * m if rest else 4
    J = np.zeros((3 * n, k + 2 * n))
    sg = pose_signs(enc, P)
    for i in range(n):
        J[3 * i:3 * i + 3, :4] = A[i]
        if rest:
            J[3 * i:3 * i + 3, 4 + 2 * ses[i]:6 + 2 * ses[i]] = -M[i][:, :2] * sg[i]
        J[3 * i:3 * i + 3, k + 2 * i:k + 2 * i + 2] = B[i]
    H = J.T @ J
    if rest:
        Pd = rest_prior_information(enc, rest_prior_sd_counts)[4:6, 4:6]
        for j in range(m):
            H[4 + 2 * j:6 + 2 * j, 4 + 2 * j:6 + 2 * j] += Pd
    JM = np.zeros((k + 2 * n, n, 3))
    for i in range(n):
        JM[:, i, :] = J[3 * i:3 * i + 3].T @ M[i]
    return H, JM, k


def reading_influence(axes_deg, pattern_deg: np.ndarray, encoders: EncoderModel | None = None,
                      rest_prior_sd_counts: float | str | None = REST_PRIOR, sessions: np.ndarray | None = None
                      ) -> np.ndarray:
    """(4, n, 3) how a fixed error of each reading (ψ, θ, φ of each sample, rad) moves the ML estimate
    of the axis angles (rad), linearised at the truth: ``−(JᵀJ + P)⁻¹JᵀM``, with every sample's α_i, β_i
    and (edge-outward) the rest offsets δ estimated too, δ under its prior ``P``.

    Why: the bound is the covariance of *random* reading errors. A rig's errors are partly repeatable
    (a rig's coast can differ from pose to pose but the same way on every run of a pattern); what such
    a fixed error does to the axes is this map applied to it, a bias the bound does not contain.
    Applied to random errors of covariance Σ it gives
    the estimator's own covariance L Σ Lᵀ (no prior variance in it, unlike the Bayesian bound).
    ``sessions``: the acquisition of each sample when several are identified together (a δ pair each)."""
    enc = encoders or EncoderModel.paper()
    H, JM, k = _linearised_ml(axes_deg, pattern_deg, enc, rest_prior_sd_counts, sessions)
    n = JM.shape[1]
    return -np.linalg.solve(H, JM.reshape(k + 2 * n, 3 * n))[:4].reshape(4, n, 3)


def rest_prior_pull(axes_deg, pattern_deg: np.ndarray, encoders: EncoderModel,
                    rest_prior_sd_counts: float | str | None = REST_PRIOR) -> np.ndarray:
    """(4, 2) how the ML axes (rad) move per radian of (prior mean − true) rest offset δ_ψ, δ_θ,
    linearised at the truth: the bias of a prior centred off the rig's real coast (zeros without rest
    offsets). The bound counts the prior's sd as random; a wrong prior mean is the same in every run."""
    if not uses_rest_offsets(encoders):
        return np.zeros((4, 2))
    H, _, _ = _linearised_ml(axes_deg, pattern_deg, encoders, rest_prior_sd_counts)
    Pd = rest_prior_information(encoders, rest_prior_sd_counts)[4:6, 4:6]
    g = np.zeros((H.shape[0], 2))
    g[4:6] = Pd
    return np.linalg.solve(H, g)[:4]


def axis_errors_deg(d_axes_rad: np.ndarray, axes_deg) -> tuple[float, float]:
    """(TTJ, STJ) angle between the axes and the axes moved by ``d_axes_rad`` (4 angles), degrees,
    to first order (the tangent-plane norm :func:`axis_variances` uses)."""
    d = np.asarray(d_axes_rad, float)
    vt, vs = axis_variances(np.outer(d, d), np.radians(axes_deg))
    return math.degrees(math.sqrt(max(vt, 0.0))), math.degrees(math.sqrt(max(vs, 0.0)))


def crb_sessions(axes_deg, patterns_deg: list[np.ndarray], encoders: EncoderModel | None = None,
                 rest_prior_sd_counts: float | str | None = REST_PRIOR) -> Bound:
    """:func:`crb` of several acquisitions identified together (``identify FIRST.csv SECOND.csv``):
    each has its own rest offsets δ (marginalised per session), so the axes' information is the sum
    of the sessions' :func:`information`. Without rest offsets this is :func:`crb` of all poses."""
    enc = encoders or EncoderModel.paper()
    pats = [np.asarray(p, float).reshape(-1, 2) for p in patterns_deg]
    if not uses_rest_offsets(enc):
        return crb(axes_deg, np.vstack(pats), enc, rest_prior_sd_counts)
    try:
        F = sum(information(axes_deg, p, enc, None, rest_prior_sd_counts) for p in pats)
    except ChainError as exc:
        raise SolverFailure(f"the pattern is not reachable for axes {tuple(axes_deg)}: {exc}") from None
    w, V = np.linalg.eigh(F)
    n = sum(len(p) for p in pats)
    if w[0] <= w[-1] * 1e-14:
        return Bound(math.inf, math.inf, np.full((4, 4), np.inf), n)
    C = (V / w) @ V.T
    vt, vs = axis_variances(C, np.radians(axes_deg))
    return Bound(math.degrees(math.sqrt(vt)), math.degrees(math.sqrt(vs)), C, n)


def crb_at_rest_offsets(axes_deg, patterns_deg: list[np.ndarray] | np.ndarray, encoders: EncoderModel,
                        true_offsets_counts, rest_prior_sd_counts: float | str | None = REST_PRIOR) -> Bound:
    """Bound on the mean squared axis error of identify for a rig whose rest offsets δ are *fixed*
    (``true_offsets_counts``: (ψ, θ) counts per session, or one pair for all), not drawn from the prior.

    Why a second bound: :func:`crb` and :func:`crb_sessions` marginalise δ over its prior as if each
    session drew its coast from it (a Bayesian bound: what a design should expect of an unknown rig).
    A Monte-Carlo of one rig keeps δ fixed, and identify (ML in the readings, δ under its prior)
    then trades the prior's variance for a bias: the prior pulls δ towards its mean by
    ``H⁻¹P(μ − δ)``, the same in every run. For any estimator with that bias gradient the Cramér-Rao
    bound of the covariance is ``H⁻¹ G H⁻¹`` (G the data information over axes and every session's δ,
    the α_i, β_i eliminated; H = G + P), so its mean squared error is at least
    ``H⁻¹ G H⁻¹ + b bᵀ``, b that bias; identify attains it to first order. It lies between the bound
    with δ known (δ at the prior mean) and the Bayesian bound when the prior's sd covers the offset.
    Uniform quantisation (no δ): the ordinary :func:`crb`."""
    enc = encoders
    pats = ([np.asarray(patterns_deg, float).reshape(-1, 2)] if not isinstance(patterns_deg, (list, tuple))
            else [np.asarray(p, float).reshape(-1, 2) for p in patterns_deg])
    if not uses_rest_offsets(enc):
        return crb(axes_deg, np.vstack(pats), enc)
    m = len(pats)
    true = np.broadcast_to(np.asarray(true_offsets_counts, float).reshape(-1, 2), (m, 2))
    k = 4 + 2 * m
    G = np.zeros((k, k))
    try:
        for j, P in enumerate(pats):
            Gj = joint_information(axes_deg, P, enc)
            d = slice(4 + 2 * j, 6 + 2 * j)
            G[:4, :4] += Gj[:4, :4]
            G[:4, d], G[d, :4], G[d, d] = Gj[:4, 4:], Gj[4:, :4], Gj[4:, 4:]
    except ChainError as exc:
        raise SolverFailure(f"the pattern is not reachable for axes {tuple(axes_deg)}: {exc}") from None
    Pd = rest_prior_information(enc, rest_prior_sd_counts)[4:, 4:]
    Pm = np.kron(np.eye(m), Pd)
    H = G.copy()
    H[4:, 4:] += Pm
    step = math.radians(enc.gimbal_step_deg)
    prior_delta = 0.5 - np.asarray(enc.coast_prior_counts, float)
    g = np.zeros(k)
    g[4:] = Pm @ ((prior_delta[None, :] - true).ravel() * step)
    Hi = np.linalg.inv(H)
    b = (Hi @ g)[:4]
    C = (Hi @ G @ Hi)[:4, :4] + np.outer(b, b)
    vt, vs = axis_variances(C, np.radians(axes_deg))
    return Bound(math.degrees(math.sqrt(vt)), math.degrees(math.sqrt(vs)), C, sum(len(p) for p in pats))


def paper_estimator_sd(axes_deg, pattern_deg: np.ndarray, encoders: EncoderModel | None = None) -> tuple[float, float]:
    """Predicted RMS axis error of the paper's equal-weight Frobenius estimator (sandwich covariance).

    ``H⁻¹ JᵀΩJ H⁻¹`` with J the Jacobian of the equal-weight residual and Ω the covariance the
    encoder model implies for it; ≥ the Cramér-Rao bound. Uniform rest model only (the δ of an
    edge-outward session are not part of it).
    """
    enc = encoders or EncoderModel.paper()
    pattern_deg = np.asarray(pattern_deg, float)
    n = len(pattern_deg)
    st = chain_states(axes_deg, pattern_deg)
    ax = np.radians(axes_deg)
    meas = np.column_stack([np.radians(pattern_deg), st[:, 2]])
    sig = np.radians(enc.sigma_deg())
    A, B = sample_jacobians("paper").map(n)(ax, st[:, :2].T, meas.T, sig)
    A, B = np.asarray(A), np.asarray(B)
    J = np.zeros((3 * n, 4 + 2 * n))
    sr2 = float(np.sum(sig ** 2) / 3)
    Om = np.zeros((3 * n, 3 * n))
    for i in range(n):
        J[3 * i:3 * i + 3, :4] = A[:, 4 * i:4 * i + 4]
        J[3 * i:3 * i + 3, 4 + 2 * i:6 + 2 * i] = B[:, 2 * i:2 * i + 2]
        E = kin.encoder_directions(*meas[i])
        Om[3 * i:3 * i + 3, 3 * i:3 * i + 3] = E @ np.diag(sig ** 2) @ E.T / sr2
    H_inv = np.linalg.pinv(J.T @ J)
    C = (H_inv @ J.T @ Om @ J @ H_inv)[:4, :4]
    vt, vs = axis_variances(C, ax)
    return math.degrees(math.sqrt(vt)), math.degrees(math.sqrt(vs))


def expected_crb(pattern_deg: np.ndarray, encoders: EncoderModel | None = None, prior: AxisPrior = DEFAULT_PRIOR,
                 kind: str = "cubature") -> dict:
    """Expected bound over the prior's deterministic sample set.

    Returns ``{"ttj_rms_deg", "stj_rms_deg"}`` (root of the prior-averaged variance, the quantity the
    design minimises), the per-point bounds and how many prior points could not reach the pattern.
    """
    pts, w = prior.points(kind)
    vt = vs = 0.0
    per = []
    unreachable = 0
    wsum = 0.0
    for p, wk in zip(pts, w):
        try:
            b = crb(p, pattern_deg, encoders)
        except SolverFailure:
            unreachable += 1
            continue
        per.append((tuple(p), b.ttj_sd_deg, b.stj_sd_deg))
        vt += wk * b.ttj_sd_deg ** 2
        vs += wk * b.stj_sd_deg ** 2
        wsum += wk
    if wsum == 0:
        raise SolverFailure("the pattern is unreachable for every prior sample of axes")
    return {"ttj_rms_deg": math.sqrt(vt / wsum), "stj_rms_deg": math.sqrt(vs / wsum), "points": per,
            "unreachable": unreachable}


# --- patterns at a given acquisition time (for comparisons) -----------------------------------

def fill_duration(pattern_deg: np.ndarray, limits: RigLimits, duration_s: float, settle_s: float = SETTLE_S,
                  start_deg=(0.0, 0.0)) -> np.ndarray:
    """Repeat ``pattern_deg`` (a serpentine; every other pass reversed) as often as fits in the time."""
    pat = np.asarray(pattern_deg, float)
    out = np.empty((0, 2))
    k = 0
    while True:
        nxt = np.vstack([out, pat if k % 2 == 0 else pat[::-1]])
        _, total = schedule(nxt, limits, settle_s, start_deg)
        if total > duration_s:
            break
        out = nxt
        k += 1
    if len(out) == 0:  # not even one pass: truncate
        for m in range(len(pat), 0, -1):
            if schedule(pat[:m], limits, settle_s, start_deg)[1] <= duration_s:
                return pat[:m]
    return out


def largest_grid(amp_deg: float, limits: RigLimits, duration_s: float, settle_s: float = SETTLE_S) -> np.ndarray:
    """The finest N×N serpentine grid over ±amp whose stop-and-go tour fits the time."""
    best = grid_pattern(amp_deg, 2)
    for m in range(2, 40):
        g = grid_pattern(amp_deg, m)
        if schedule(g, limits, settle_s)[1] > duration_s:
            break
        best = g
    return best
