"""Paced mode (an exercise with ``period_s``): minimum-jerk repetition of a given period, a QP (osqp).

The unknown is the path parameter x_k ∈ [0, 1] of one repetition on the control-rate grid (x = 0
at the first end, the path running through the other end(s) and back). Minimise Σ (Δ³x)² (the
discrete jerk) subject to

* rest at both ends of the repetition (three equal samples), holds as equality constraints
  (x fixed on every sample of each hold window, which also puts the ends at rest);
* bounds 0 ≤ x ≤ 1 (the path lies within the ROM by construction, so this bounds the angles);
* joint speed ``|x_{k+1} − x_k| ≤ cap·dt / max|joint'(x)|`` (linear).

The gimbal velocity/acceleration/jerk limits are nonlinear in x; they are checked on the samples
afterwards, and :func:`minimum_period` finds (by bisection) the shortest feasible period to report.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ankle_ocp.errors import SolverFailure


@dataclass
class RepSpec:
    """Where one repetition must be, as fractions of x: ``waypoints[i]`` reached at the end of
    stroke i and held for ``hold_s`` (the last waypoint closes the repetition)."""

    waypoints: tuple[float, ...]   #: e.g. (1.0, 0.0) for end → end → back
    hold_s: float
    max_step: float                #: bound on |Δx| per sample (joint speed cap)


def _third_difference(n: int) -> sp.csc_matrix:
    return sp.diags([-1.0, 3.0, -3.0, 1.0], [0, 1, 2, 3], shape=(n - 3, n), format="csc")


def solve_rep(spec: RepSpec, period_s: float, dt: float) -> np.ndarray | None:
    """x samples (n+1,) of one repetition of ``period_s``, or None if the QP is infeasible."""
    m = len(spec.waypoints)
    n_hold = int(round(spec.hold_s / dt))
    n_total = int(round(period_s / dt))
    n_move = (n_total - m * n_hold) // m
    if n_move < 4:
        return None
    n_total = m * (n_move + n_hold)
    n = n_total + 1
    fixed: dict[int, float] = {0: 0.0, 1: 0.0, 2: 0.0}
    k = 0
    for w in spec.waypoints:
        k += n_move
        for i in range(k, k + n_hold + 1):
            fixed[i] = w
        k += n_hold
    last = spec.waypoints[-1]
    for i in (n - 3, n - 2, n - 1):
        fixed[i] = last
    D3 = _third_difference(n)
    P = sp.triu(D3.T @ D3, format="csc")
    q = np.zeros(n)
    D1 = sp.diags([-1.0, 1.0], [0, 1], shape=(n - 1, n), format="csc")
    A = sp.vstack([sp.identity(n, format="csc"), D1], format="csc")
    lo = np.concatenate([np.zeros(n), -spec.max_step * np.ones(n - 1)])
    hi = np.concatenate([np.ones(n), spec.max_step * np.ones(n - 1)])
    for i, v in fixed.items():
        lo[i] = hi[i] = v
    prob = osqp.OSQP()
    prob.setup(P, q, A, lo, hi, verbose=False, eps_abs=1e-6, eps_rel=1e-6, max_iter=20000, polishing=False)
    res = prob.solve(raise_error=False)
    status = str(res.info.status).lower()
    if "infeasible" in status:
        return None
    if res.x is None or not np.all(np.isfinite(res.x)):
        raise SolverFailure(f"osqp failed on the paced repetition ({res.info.status})")
    # ADMM is accurate to ~1e-6, too coarse for third differences at 100 Hz: take osqp's active set
    # and solve the equality-constrained QP exactly (KKT system), adding any violated bound.
    x = np.asarray(res.x, dtype=float)
    Ad = A.tocsr()
    step = np.abs(np.diff(x))
    act = set(fixed) | {n + int(i) for i in np.nonzero(step > spec.max_step * (1 - 1e-3))[0]}
    Pfull = (D3.T @ D3).tocsc()
    for _ in range(20):
        rows = sorted(act)
        E = Ad[rows]
        Ax0 = Ad @ x
        e = np.where(np.abs(Ax0[rows] - lo[rows]) <= np.abs(Ax0[rows] - hi[rows]), lo[rows], hi[rows])
        K = sp.bmat([[Pfull, E.T], [E, None]], format="csc")
        with warnings.catch_warnings():
            warnings.simplefilter("error", spla.MatrixRankWarning)
            try:
                sol = spla.spsolve(K, np.concatenate([np.zeros(n), e]))
            except (RuntimeError, spla.MatrixRankWarning):
                return None
        xn = sol[:n]
        if not np.all(np.isfinite(xn)):
            break
        viol = np.nonzero((Ad @ xn < lo - 1e-12) | (Ad @ xn > hi + 1e-12))[0]
        x = xn
        if viol.size == 0:
            break
        act |= set(int(v) for v in viol)
    else:
        raise SolverFailure("paced repetition: active-set refinement of the osqp solution did not converge")
    if np.any(Ad @ x < lo - 1e-9) or np.any(Ad @ x > hi + 1e-9):
        return None
    x = np.clip(x, 0.0, 1.0)
    for i, v in fixed.items():
        x[i] = v
    return x


def minimum_period(feasible, start_s: float, dt: float, tol_s: float = 0.05) -> float:
    """Smallest period (to ``tol_s``) for which ``feasible(period)`` holds, searching upward from ``start_s``."""
    lo, hi = start_s, max(start_s, dt) * 1.5
    for _ in range(30):
        if feasible(hi):
            break
        lo, hi = hi, hi * 1.5
    else:
        return math.inf
    while hi - lo > tol_s:
        mid = 0.5 * (lo + hi)
        if feasible(mid):
            hi = mid
        else:
            lo = mid
    return math.ceil(hi / tol_s) * tol_s
