"""Polish of a large session's fit on all rows: Levenberg-Marquardt with the α_i, β_i eliminated.

The global search runs on a spread subset; its optimum is then refined on every row. The
objective is the same sum of squares Ipopt minimises (:func:`identification.residuals.
orientation_blocks`, in closed form), and its Jacobian is block-arrow (each row depends on the shared
axis angles and on its own α_i, β_i), so each step is a 4×4 Schur-complement solve plus n
independent 2×2 solves, all as arrays: linear in n with a small constant, where a sparse
interior-point solve of all 2n + 4 unknowns repeats the search's work. Orientation-only sessions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from identification.residuals import data_matrices, orientation_blocks

#: converged when no shared unknown moves by more than this many of its (Gauss-Newton) sd
STEP_TOL_SD = 1e-4
MAX_ITER = 50


@dataclass
class PolishResult:
    x: np.ndarray
    objective: float
    iterations: int
    converged: bool


def _inverse_2x2(M: np.ndarray) -> np.ndarray:
    """Inverses of a stack (n, 2, 2) of invertible matrices, in closed form."""
    a, b, c, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1]
    out = np.stack([d, -b, -c, a], axis=1).reshape(-1, 2, 2)
    return out / (a * d - b * c)[:, None, None]


def polish(axes_rad: np.ndarray, q0: np.ndarray, data: np.ndarray, estimator: str) -> PolishResult:
    """Minimise Σ ½|r_i(s, q_i)|² from ``axes_rad`` (4,) and ``q0`` (n, 2); ``data`` the (18, n)
    per-sample data of :func:`identification.nlp.pack_parameters`. Joint angles stay within ±π/2
    (the NLP's bounds): a step that leaves them is rejected as one that does not descend."""
    R_meas, W = data_matrices(np.asarray(data, float))
    s, q = np.asarray(axes_rad, float).copy(), np.asarray(q0, float).copy()

    def evaluate(s, q):
        return orientation_blocks(s, q, R_meas, W, estimator, objective=True)

    r, A, B = evaluate(s, q)
    f = 0.5 * float(np.sum(r * r))
    lam = 1e-8
    converged = False
    it = 0
    for it in range(1, MAX_ITER + 1):
        Bt = B.transpose(0, 2, 1)
        Hqq = Bt @ B                                         # (n, 2, 2)
        Hsq = A.transpose(0, 2, 1) @ B                       # (n, 4, 2)
        A2 = A.reshape(-1, 4)
        Hss = A2.T @ A2
        gq = (Bt @ r[:, :, None])[:, :, 0]                   # (n, 2)
        gs = A2.T @ r.reshape(-1)
        while True:
            Dinv = _inverse_2x2(Hqq + lam * (Hqq * np.eye(2) + 1e-12 * np.eye(2)))
            C = Hsq @ Dinv                                   # (n, 4, 2)
            Cw = C.transpose(1, 0, 2).reshape(4, -1)         # (4, 2n): Σ_i over the rows as one product
            S = Hss + lam * np.diag(np.diag(Hss)) - Cw @ Hsq.transpose(1, 0, 2).reshape(4, -1).T
            rhs = -(gs - Cw @ gq.reshape(-1))
            ds = np.linalg.solve(S, rhs)
            dq = -(Dinv @ (gq + (Hsq.transpose(0, 2, 1) @ ds))[:, :, None])[:, :, 0]
            q_new = q + dq
            ok = np.all(np.abs(q_new) < np.pi / 2)
            if ok:
                r_new, A_new, B_new = evaluate(s + ds, q_new)
                f_new = 0.5 * float(np.sum(r_new * r_new))
            if ok and f_new <= f:
                break
            lam = max(lam * 10, 1e-6)
            if lam > 1e10:
                return PolishResult(np.concatenate([s, q.ravel()]), f, it, False)
        sd = np.sqrt(np.clip(np.diag(np.linalg.pinv(S)), 1e-300, None))
        s, q, f, r, A, B = s + ds, q_new, f_new, r_new, A_new, B_new
        lam = max(lam / 10, 1e-12)
        if np.max(np.abs(ds) / sd) < STEP_TOL_SD:
            converged = True
            break
    return PolishResult(np.concatenate([s, q.ravel()]), f, it, converged)
