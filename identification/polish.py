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
        Hqq = np.einsum("nmi,nmj->nij", B, B)
        Hsq = np.einsum("nmi,nmj->nij", A, B)
        Hss = np.einsum("nmi,nmj->ij", A, A)
        gq = np.einsum("nmi,nm->ni", B, r)
        gs = np.einsum("nmi,nm->i", A, r)
        while True:
            D = Hqq + lam * (Hqq * np.eye(2) + 1e-12 * np.eye(2))
            Dinv = np.linalg.inv(D)
            C = Hsq @ Dinv                                   # (n, 4, 2)
            S = Hss + lam * np.diag(np.diag(Hss)) - np.einsum("nij,nkj->ik", C, Hsq)
            rhs = -(gs - np.einsum("nij,nj->i", C, gq))
            ds = np.linalg.solve(S, rhs)
            dq = -np.einsum("nij,nj->ni", Dinv, gq + np.einsum("nki,k->ni", Hsq, ds))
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
