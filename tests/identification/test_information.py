"""The rest spread's one-step estimate (``identification.information.residual_expectation``).

identify estimates the spread of a servo's rest position around its offset from the gimbal
residuals. The old fixed point σ² ← σ²·Σr²/Σ(1 − h) converged at ~0.8 per iteration on the twin
(the platform's quantisation dominates the residual) and stopped after 12 iterations 2-3× too
large; the moment equation E[Σr_g²] = Σr_g² with the expected residual under mismatched weights
is solved in one step. Checked here: the expectation against a dense hat matrix on random
block-arrow Jacobians (with a prior), and that identify (ML and the paper's estimator) now converges
in a few iterations."""
from __future__ import annotations

import numpy as np

from hil.acquire import acquire
from ankle_ocp.formats.pattern import paper_pattern
from hil.sim_rig import SimRig
from identification.fit import identify
from identification.information import expected_squared_residual, residual_expectation


def _blocks(rng, n=7, m=3, k=5, e=2):
    A = rng.normal(size=(n, m, k))
    B = rng.normal(size=(n, m, 2))
    psd = rng.uniform(0.5, 2.0, e)
    Hqq_inv = np.linalg.inv(np.einsum("nmi,nmj->nij", B, B))
    G = A.transpose(0, 2, 1) - (np.einsum("nmk,nmi->nki", A, B) @ Hqq_inv) @ B.transpose(0, 2, 1)
    S = np.einsum("nkm,nmj->kj", G, A)
    S[k - e:, k - e:] += np.diag(1.0 / psd ** 2)
    return A, B, psd, Hqq_inv, G, np.linalg.inv(S)


def test_expected_residuals_match_the_dense_hat_matrix():
    rng = np.random.default_rng(3)
    n, m, k, e = 7, 3, 5, 2
    A, B, psd, Hqq_inv, G, S_inv = _blocks(rng, n, m, k, e)
    ex = residual_expectation(B, Hqq_inv, G, S_inv, np.diag(1.0 / psd ** 2))
    # dense Jacobian of the stacked residuals [samples; prior pseudo-observations] in (s, q_1..q_n)
    J = np.zeros((n * m + e, k + 2 * n))
    for i in range(n):
        J[i * m:(i + 1) * m, :k] = A[i]
        J[i * m:(i + 1) * m, k + 2 * i:k + 2 * i + 2] = B[i]
    J[n * m:, k - e:k] = np.diag(1.0 / psd)
    R = np.eye(n * m + e) - J @ np.linalg.pinv(J.T @ J) @ J.T          # residual maker
    d = rng.uniform(0.2, 3.0, m)                                        # true / assumed variance per entry
    D = np.concatenate([np.tile(d, n), np.ones(e)])
    want = np.array([sum((R[i * m + g] ** 2 * D).sum() for i in range(n)) for g in range(m)])
    got = ex["T"] @ d + ex["t_prior"]
    assert np.allclose(got, want, rtol=1e-9, atol=1e-12)
    lev = np.array([sum(1.0 - (np.eye(n * m + e) - R)[i * m + g, i * m + g] for i in range(n)) for g in range(m)])
    assert np.allclose(ex["T"].sum(axis=1) + ex["t_prior"], lev)      # all d = 1: Σ(1 − h)


def test_expected_squared_residual_of_the_unweighted_fit():
    """The paper's estimator's moment equation: tr((I − P)Ω) against the dense projection, no prior."""
    rng = np.random.default_rng(5)
    n, m, k = 6, 3, 4
    A, B, _, Hqq_inv, G, _ = _blocks(rng, n, m, k, 0)
    S_pinv = np.linalg.inv(np.einsum("nkm,nmj->kj", G, A))
    L = rng.normal(size=(n, m, m))
    Om = L @ L.transpose(0, 2, 1)                                       # any covariance blocks
    J = np.zeros((n * m, k + 2 * n))
    for i in range(n):
        J[i * m:(i + 1) * m, :k] = A[i]
        J[i * m:(i + 1) * m, k + 2 * i:k + 2 * i + 2] = B[i]
    R = np.eye(n * m) - J @ np.linalg.pinv(J.T @ J) @ J.T
    Od = np.zeros((n * m, n * m))
    for i in range(n):
        Od[i * m:(i + 1) * m, i * m:(i + 1) * m] = Om[i]
    assert np.isclose(expected_squared_residual(B, Hqq_inv, G, S_pinv, Om), np.trace(R @ Od @ R.T), rtol=1e-9)


def test_identify_estimates_the_spread_in_a_few_iterations():
    # seed 1: the estimate oscillates around its fixed point when re-weighted (slope ~ −0.5; without
    # the secant step still unconverged after 12 iterations); seed 2: well above the floor
    for seed in (1, 2):
        rig = SimRig(sim_axes=(12.0, 75.0, 38.0, 26.0), realtime=False, seed=seed)
        s = acquire(rig, paper_pattern(), None, echo=None)
        rest = identify(s).model.extra["fit"]["weights"]["rest"]
        assert rest["converged"] and rest["iterations"] <= 8, rest
        # below the conservative start (0.144), at or above the floor (0.02); 16 poses leave it noisy
        assert 0.02 <= rest["spread_sd_counts"] < 0.1, rest
        # the paper's estimator estimates it from its own residuals (E[rᵀr] = tr((I − P)Ω)); from ML-whitened
        # residuals at its solution the loop cycled on emulator sessions (0.02 → 0.89 → 0.62 count)
        fit = identify(s, estimator="paper").model.extra["fit"]
        assert fit["weights"]["rest"]["converged"] and fit["weights"]["rest"]["iterations"] <= 8, fit
        assert abs(fit["residual_variance_ratio"] - 1.0) < 0.02 or fit["weights"]["rest"]["spread_sd_counts"] == 0.02
