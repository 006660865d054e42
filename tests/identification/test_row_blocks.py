"""The O(n) per-row elimination (identification.row_blocks) against the dense Gauss-Newton algebra
it replaces: same shared covariance, same per-row influence, on a small fit with rest offsets."""
from __future__ import annotations

import casadi as ca
import numpy as np

from identification.nlp import pack_parameters, sample_data
from identification.residuals import (data_matrices, orientation_blocks, rotation_residual, sample_objective_jacobians,
                                      sample_residual_jacobians)
from identification.row_blocks import eliminate_own, row_blocks, shared_information


def _dense(ax, q, meas, sig, dirs, b):
    """Full residual vector and dense Jacobian over [axes, α1, β1, …, b] by CasADi AD."""
    n = len(meas)
    x = ca.SX.sym("x", 4 + 2 * n + 2)
    res = []
    for i in range(n):
        m_eff = ca.DM(meas[i]) - ca.vertcat(dirs[i, 0] * x[-2], dirs[i, 1] * x[-1], 0)
        res.append(rotation_residual("ml")(x[:4], x[4 + 2 * i:6 + 2 * i], m_eff, sig))
    r = ca.vertcat(*res)
    f = ca.Function("f", [x], [r, ca.jacobian(r, x)])
    r, J = f(np.r_[ax, q.ravel(), b])
    return np.asarray(r).ravel(), np.asarray(J)


def test_eliminated_information_equals_dense_inverse_block():
    rng = np.random.default_rng(3)
    n = 12
    ax = np.radians([10.0, 80.0, 42.0, 22.0])
    q = rng.uniform(-0.3, 0.3, (n, 2))
    meas = rng.uniform(-0.3, 0.3, (n, 3))
    sig = np.radians([0.07, 0.07, 0.025])
    dirs = rng.choice([-1.0, 0.0, 1.0], (n, 2))
    b = np.radians([0.05, -0.03])
    r, Js, Jq = row_blocks(ax, q, meas, sig, "ml", dirs, b)
    r_d, J = _dense(ax, q, meas, sig, dirs, b)
    assert np.allclose(r.ravel(), r_d, atol=1e-12)
    keep = np.r_[0:4, 4 + 2 * n:6 + 2 * n]
    assert np.allclose(Js.reshape(3 * n, 6), J[:, keep], atol=1e-12)
    H_inv = np.linalg.inv(J.T @ J)
    w = rng.uniform(0.5, 1.0, n)
    Jt = eliminate_own(Js, Jq)
    assert np.allclose(np.linalg.inv(shared_information(Jt)), H_inv[np.ix_(keep, keep)], rtol=1e-8, atol=0)
    # weighted, and the shared part of the least-squares step as a sum of per-row terms
    W = np.repeat(w, 3)
    Hw_inv = np.linalg.inv(J.T @ (W[:, None] * J))
    S_inv = np.linalg.inv(shared_information(Jt, w))
    assert np.allclose(S_inv, Hw_inv[np.ix_(keep, keep)], rtol=1e-8, atol=0)
    step_dense = (Hw_inv @ J.T @ (W * r_d))[keep]
    step_rows = S_inv @ np.einsum("n,nip,ni->p", w, Jt, r)
    assert np.allclose(step_rows, step_dense, rtol=1e-7, atol=1e-12)


def test_closed_form_blocks_equal_casadi_derivatives():
    """identification.residuals.orientation_blocks (closed-form Jacobians, as arrays) against
    CasADi's automatic derivatives of the same residuals, both estimators, both residual forms, at
    random axes away from the truth and random joint angles (so the residuals are not small)."""
    rng = np.random.default_rng(11)
    n = 9
    meas = np.radians(rng.uniform(-25.0, 25.0, (n, 3)))
    sig = np.radians([0.2, 0.2, 0.07])
    for est in ("ml", "paper"):
        D = sample_data(pack_parameters(meas, sig, None, 0.05, 75.0, est), n)[:18]
        ax = np.radians([10.0, 79.0, 42.0, 22.0]) + rng.normal(0.0, 0.2, 4)
        q = rng.uniform(-0.6, 0.6, (n, 2))
        for objective, f in ((False, sample_residual_jacobians(est, False)), (True, sample_objective_jacobians(est, False))):
            r, Js, Jq = orientation_blocks(ax, q, *data_matrices(D), est, objective=objective)
            r0, a0, b0 = f.map(n)(ax, q.T, D, 1.0)
            m = r.shape[1]
            assert m == (9 if objective and est == "paper" else 3)
            np.testing.assert_allclose(r, np.asarray(r0).T, rtol=0, atol=1e-12)
            np.testing.assert_allclose(Js, np.asarray(a0).reshape(m, n, 4).transpose(1, 0, 2), rtol=0, atol=1e-9)
            np.testing.assert_allclose(Jq, np.asarray(b0).reshape(m, n, 2).transpose(1, 0, 2), rtol=0, atol=1e-9)
