"""Per-row Jacobian blocks of the orientation fit, and the shared unknowns' information in O(n).

The identification problem has a block-arrow structure: a few *shared* unknowns (the four axis
angles, optionally the two gimbal rest offsets δ and more) and two *own* unknowns per row (α_i, β_i)
that only row i's three residuals depend on. Forming the dense Jacobian and inverting JᵀJ costs
O(n³) and, at the 6,000 rows of a one-minute continuous session, gigabytes. Eliminating each row's
own unknowns instead (a Schur complement per row) gives everything the uncertainty needs in O(n):

* :func:`row_blocks` — r_i (3), ∂r_i/∂shared (3×p) and ∂r_i/∂(α_i, β_i) (3×2) for all rows, from one
  CasADi function of one row mapped over the rows (the same :func:`~identification.residuals.rotation_residual`
  Ipopt minimises);
* :func:`eliminate_own` — J̃_i = (I − J_q,i (J_q,iᵀJ_q,i)⁻¹ J_q,iᵀ) J_s,i, the part of row i's shared
  sensitivity its own α_i, β_i cannot absorb. Then the shared block of (JᵀWJ)⁻¹ is S⁻¹ with
  S = Σ w_i J̃_iᵀJ̃_i, and the shared part of the Gauss-Newton step −(JᵀWJ)⁻¹JᵀWε is
  −S⁻¹ Σ w_i J̃_iᵀ ε_i: a sum of per-row terms, which is what a sandwich covariance needs.
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from identification.residuals import rotation_residual


@lru_cache(maxsize=None)
def _row_jacobian(estimator: str) -> ca.Function:
    """One row: (axes 4, q 2, meas 3, σ 3, d 2, b 2) → r (3), ∂r/∂[axes, b] (3×6), ∂r/∂q (3×2).

    The gimbal readings are corrected by the rest offsets, meas − (d_ψ·b_ψ, d_θ·b_θ, 0), d the
    row's known multiplier of each offset (0 where the model has none)."""
    ax, q, m, sig = ca.SX.sym("ax", 4), ca.SX.sym("q", 2), ca.SX.sym("m", 3), ca.SX.sym("sig", 3)
    d, b = ca.SX.sym("d", 2), ca.SX.sym("b", 2)
    m_eff = m - ca.vertcat(d[0] * b[0], d[1] * b[1], 0)
    r = rotation_residual(estimator)(ax, q, m_eff, sig)
    shared = ca.vertcat(ax, b)
    return ca.Function(f"row_jac_{estimator}", [ax, q, m, sig, d, b],
                       [r, ca.jacobian(r, shared), ca.jacobian(r, q)])


def row_blocks(axes_rad: np.ndarray, q_rad: np.ndarray, meas_rad: np.ndarray, sigma_rad: np.ndarray,
               estimator: str, directions: np.ndarray | None = None, offsets_rad: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals and Jacobian blocks of every row at the solution.

    ``q_rad`` (n, 2) the rows' α, β; ``meas_rad`` (n, 3) the raw readings; ``directions`` (n, 2) and
    ``offsets_rad`` (2,) the rest-offset model (None: no offsets, and the shared unknowns are the
    four axis angles only). Returns r (n, 3), J_shared (n, 3, p) with p = 4 or 6 (axes, then the
    two offsets), J_own (n, 3, 2)."""
    n = len(meas_rad)
    d = np.zeros((n, 2)) if directions is None else np.asarray(directions, float)
    b = np.zeros(2) if offsets_rad is None else np.asarray(offsets_rad, float)
    f = _row_jacobian(estimator).map(n, "serial")
    r, Js, Jq = f(np.asarray(axes_rad, float), np.asarray(q_rad, float).T, np.asarray(meas_rad, float).T,
                  np.asarray(sigma_rad, float), d.T, b)
    r = np.asarray(r).T                                            # (n, 3)
    Js = np.asarray(Js).reshape(3, n, 6).transpose(1, 0, 2)   # mapped: [J_1 … J_n] side by side
    Jq = np.asarray(Jq).reshape(3, n, 2).transpose(1, 0, 2)
    p = 4 if directions is None else 6
    return r, Js[:, :, :p], Jq


def eliminate_own(J_shared: np.ndarray, J_own: np.ndarray) -> np.ndarray:
    """(n, 3, p) J̃_i: each row's shared sensitivity with what its own α_i, β_i absorb projected out."""
    G = np.einsum("nia,nib->nab", J_own, J_own)                     # (n, 2, 2)
    X = np.linalg.solve(G, np.einsum("nia,nip->nap", J_own, J_shared))
    return J_shared - np.einsum("nia,nap->nip", J_own, X)


def shared_information(J_tilde: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """S = Σ_i w_i J̃_iᵀ J̃_i: the information about the shared unknowns, the rows' own eliminated."""
    w = np.ones(len(J_tilde)) if weights is None else np.asarray(weights, float)
    return np.einsum("n,nip,niq->pq", w, J_tilde, J_tilde)
