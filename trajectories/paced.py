"""Paced mode (an exercise with ``period_s``): minimum-jerk repetition of a given period, a QP.

The unknown is the path parameter x_k ∈ [0, 1] of one repetition on the control-rate grid (x = 0
at the first end, the path running through the other end(s) and back). Minimise Σ (Δ³x)² (the
discrete jerk) subject to

* rest at both ends of the repetition (three equal samples), holds as equality constraints
  (x fixed on every sample of each hold window, which also puts the ends at rest);
* bounds 0 ≤ x ≤ 1 (the path lies within the ROM by construction, so this bounds the angles);
* joint speed ``|x_{k+1} − x_k| ≤ max_step`` (linear).

In the samples themselves the objective's Hessian (a sixth difference) has a condition number of
~(n/π)⁶, far beyond what any solver's tolerance can cope with, while the gimbal jerk check needs
the third differences of x to a small fraction of their size (~1e-9 in x). So the QP is posed
over scaled states instead: the free samples (the fixed ones are eliminated), V = N·Δx,
A = N²·Δ²x and the jerk U = N³·Δ³x (N the stroke length in samples, so all are O(1)), linked by
first-order difference equations, with objective ½·mean(U²) and the speed cap a bound on V. It is
solved by Clarabel's interior-point method to tight tolerances, first without the bounds on x
(rarely active; the tiny slacks near the ends slow an interior-point method) and again with them
only when that answer leaves [0, 1]. Every answer is verified by its KKT residual, computed here
from the solver's primal and dual vectors; if no solver setting gives an optimum, ``SolverFailure``.
Infeasibility is decided exactly beforehand: the constraints admit a solution iff consecutive
fixed samples are reachable at ``max_step`` per sample (see :data:`DEGENERATE` for the limit case).

The gimbal velocity/acceleration/jerk limits are nonlinear in x; they are checked on the samples
afterwards, and :func:`minimum_period` finds the shortest feasible period to report.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from typing import TYPE_CHECKING

import numpy as np

from ankle_ocp.errors import SolverFailure

if TYPE_CHECKING:
    import scipy.sparse as sp

#: Accepted KKT residuals (see :meth:`PacedQP.kkt`): an answer beyond any of these is not an optimum.
KKT_TOL = {"primal": 1e-7, "dual": 1e-7, "gap": 1e-8, "jerk": 1e-3}
#: A pair of fixed samples needing more than this fraction of the speed cap on every step in
#: between leaves the QP without interior: treated as infeasible (its only solutions are ramps at
#: the cap, which start and stop with steps of the cap per sample, far beyond any rig's limits).
DEGENERATE = 1.0 - 1e-6


@dataclass
class RepSpec:
    """Where one repetition must be, as fractions of x: ``waypoints[i]`` reached at the end of
    stroke i and held for ``hold_s`` (the last waypoint closes the repetition)."""

    waypoints: tuple[float, ...]   #: e.g. (1.0, 0.0) for end → end → back
    hold_s: float
    max_step: float                #: bound on |Δx| per sample (joint speed cap)


def layout(spec: RepSpec, period_s: float, dt: float) -> tuple[int, int, dict[int, float]] | None:
    """(number of samples n, stroke length n_move, fixed samples {index: x}) of one repetition, or
    None when a stroke would be shorter than 4 samples. The repetition lasts m·(n_move + n_hold)
    samples, the period rounded down to a multiple of the number m of strokes."""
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
            fixed[i] = float(w)
        k += n_hold
    last = float(spec.waypoints[-1])
    for i in (n - 3, n - 2, n - 1):
        fixed[i] = last
    return n, n_move, fixed


def reachable(fixed: dict[int, float], max_step: float, fraction: float = 1.0) -> bool:
    """Whether every pair of consecutive fixed samples is within ``fraction·max_step`` per step (the
    straight ramp between them then satisfies all constraints, so this decides feasibility)."""
    idx = sorted(fixed)
    return all(abs(fixed[j] - fixed[i]) <= fraction * max_step * (j - i) for i, j in zip(idx, idx[1:]))


@dataclass
class PacedQP:
    """The scaled QP of one repetition in Clarabel's form: min ½zᵀPz s.t. A z + s = b,
    s ∈ {0}^n_eq × R₊^(rest), with z = [x_free, V, A, U]."""

    P: sp.csc_matrix
    A: sp.csc_matrix
    b: np.ndarray
    n_eq: int
    n: int                 #: samples
    N: float               #: time scale (samples per stroke)
    free: np.ndarray       #: indices of the free samples
    x_fixed: np.ndarray    #: (n,) fixed values, zeros at the free samples

    @property
    def u_slice(self) -> slice:
        return slice(self.P.shape[0] - (self.n - 3), self.P.shape[0])

    def x_of(self, z: np.ndarray) -> np.ndarray:
        x = self.x_fixed.copy()
        x[self.free] = z[:len(self.free)]
        return x

    def kkt(self, z: np.ndarray, y: np.ndarray) -> dict[str, float]:
        """KKT residuals of primal ``z`` and dual ``y`` (Clarabel's sign: P z + Aᵀy = 0):

        * ``primal``: largest violation of a row (rows in units of V, A, U, and x for its bounds);
        * ``dual``: ‖P z + Aᵀy‖∞ relative to max(1, ‖P z‖∞, ‖Aᵀy‖∞), with any negative
          inequality multiplier counted in (relative to max(1, ‖y‖∞));
        * ``gap``: Σ y_i·slack_i over the inequalities relative to max(1, objective);
        * ``jerk``: ‖N³Δ³x − U‖∞ / ‖U‖∞, how well the samples' own third differences follow the
          optimal jerk (what the gimbal jerk check sees).
        """
        z, y = np.asarray(z, dtype=float), np.asarray(y, dtype=float)
        r = self.A @ z - self.b
        e = self.n_eq
        primal = max(float(np.max(np.abs(r[:e]), initial=0.0)), float(np.max(r[e:], initial=0.0)))
        Pz, Aty = self.P @ z, self.A.T @ y
        yin = y[e:]
        dual = max(float(np.max(np.abs(Pz + Aty))) / max(1.0, float(np.max(np.abs(Pz))), float(np.max(np.abs(Aty)))),
                   max(0.0, -float(np.min(yin, initial=0.0))) / max(1.0, float(np.max(np.abs(y)))))
        obj = 0.5 * float(z @ Pz)
        gap = float(np.sum(np.abs(yin * r[e:]))) / max(1.0, obj)
        u = z[self.u_slice]
        jerk = float(np.max(np.abs(np.diff(self.x_of(z), 3) * self.N ** 3 - u))) / max(float(np.max(np.abs(u))), 1e-300)
        return {"primal": primal, "dual": dual, "gap": gap, "jerk": jerk}


def build_qp(spec: RepSpec, n: int, n_move: int, fixed: dict[int, float], x_bounds: bool) -> PacedQP:
    """The scaled QP (module docstring) for the ``layout``; ``x_bounds``: include 0 ≤ x ≤ 1."""
    import scipy.sparse as sp  # local import: scipy.sparse takes ~0.3 s to load (numpy.f2py with it), every command would pay it
    N = float(n_move)
    isfix = np.zeros(n, dtype=bool)
    xfix = np.zeros(n)
    for i, v in fixed.items():
        isfix[i] = True
        xfix[i] = v
    free = np.nonzero(~isfix)[0]
    nf, nv, na, nu = len(free), n - 1, n - 2, n - 3

    def diff(k: int) -> sp.csc_matrix:
        return sp.diags([-1.0, 1.0], [0, 1], shape=(k - 1, k), format="csc")

    def eye(k: int, c: float = 1.0) -> sp.csc_matrix:
        return sp.identity(k, format="csc") * c

    D1 = diff(n)
    # N·(x_{k+1} − x_k) − V_k = 0, N·(V_{k+1} − V_k) − A_k = 0, N·(A_{k+1} − A_k) − U_k = 0
    Aeq = sp.bmat([[N * D1[:, free], eye(nv, -1.0), None, None],
                   [None, N * diff(nv), eye(na, -1.0), None],
                   [None, None, N * diff(na), eye(nu, -1.0)]], format="csc")
    beq = np.concatenate([-N * (D1[:, isfix] @ xfix[isfix]), np.zeros(na + nu)])
    pick_v = sp.hstack([sp.csc_matrix((nv, nf)), eye(nv), sp.csc_matrix((nv, na + nu))], format="csc")
    rows, rhs = [pick_v, -pick_v], [np.full(nv, N * spec.max_step)] * 2
    if x_bounds:
        pick_x = sp.hstack([eye(nf), sp.csc_matrix((nf, nv + na + nu))], format="csc")
        rows += [pick_x, -pick_x]
        rhs += [np.ones(nf), np.zeros(nf)]
    A = sp.vstack([Aeq] + rows, format="csc")
    b = np.concatenate([beq] + rhs)
    P = sp.block_diag([sp.csc_matrix((nf + nv + na, nf + nv + na)), eye(nu, 1.0 / nu)], format="csc")
    return PacedQP(P, A, b, Aeq.shape[0], n, N, free, xfix)


@dataclass
class RepSolution:
    """A verified optimum of the paced QP: samples ``x`` and the KKT residuals of the answer."""

    x: np.ndarray
    kkt: dict[str, float]
    qp: PacedQP = field(repr=False)
    z: np.ndarray = field(repr=False)
    y: np.ndarray = field(repr=False)
    status: str = ""
    iterations: int = 0
    x_bounds: bool = False  #: whether the bounds on x had to be imposed


#: Clarabel settings tried in turn until an answer passes the KKT check: tolerances of 1e-13 put
#: x within ~1e-10 of the optimum even where a speed-cap row is only weakly active; the looser
#: ones, a shorter step or less regularisation get past a rare stall.
_LOOSE = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-8}
ATTEMPTS = ({}, _LOOSE, {**_LOOSE, "max_step_fraction": 0.9}, {**_LOOSE, "static_regularization_constant": 1e-9},
            {**_LOOSE, "max_step_fraction": 0.8, "static_regularization_constant": 1e-10})


def _clarabel(qp: PacedQP, extra: dict) -> tuple[np.ndarray, np.ndarray, str, int]:
    import clarabel  # local import: clarabel and scipy.sparse load in ~0.3 s, only the planner's QP needs them
    import scipy.sparse as sp  # local import: scipy.sparse, as in build_qp
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.max_iter = 100
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-13
    st.tol_ktratio = 1e-10
    for k, v in extra.items():
        setattr(st, k, v)
    cones = [clarabel.ZeroConeT(qp.n_eq), clarabel.NonnegativeConeT(qp.A.shape[0] - qp.n_eq)]
    sol = clarabel.DefaultSolver(sp.triu(qp.P, format="csc"), np.zeros(qp.P.shape[0]), qp.A, qp.b, cones, st).solve()
    status = str(sol.status).split(".")[-1]
    return np.asarray(sol.x, dtype=float), np.asarray(sol.z, dtype=float), status, int(sol.iterations)


def solve_qp(qp: PacedQP, what: str = "paced repetition") -> tuple[np.ndarray, np.ndarray, dict[str, float], str, int]:
    """(z, y, KKT residuals, status, iterations) of a verified optimum of a feasible ``qp``;
    ``SolverFailure`` when no setting of :data:`ATTEMPTS` gives one."""
    tried = []
    for extra in ATTEMPTS:
        z, y, status, iters = _clarabel(qp, extra)
        got = z.shape == (qp.P.shape[0],) and y.shape == (qp.A.shape[0],) and np.isfinite(z).all() and np.isfinite(y).all()
        if not got:
            tried.append(f"{status} after {iters} iterations, no solution")
            continue
        res = qp.kkt(z, y)
        bad = {k: v for k, v in res.items() if not v <= KKT_TOL[k]}
        if not bad:
            return z, y, res, status, iters
        tried.append(f"{status} after {iters} iterations, KKT residuals "
                     + ", ".join(f"{k} {v:.1e}" for k, v in bad.items()))
    raise SolverFailure(f"{what}: Clarabel found no optimum of the QP ({'; '.join(tried)})")


def solve_rep_detailed(spec: RepSpec, period_s: float, dt: float) -> RepSolution | None:
    """The optimum of one repetition of ``period_s`` with its KKT residuals, or None if the QP is
    infeasible; raises ``SolverFailure`` when the solver's answer is not verified optimal."""
    lay = layout(spec, period_s, dt)
    if lay is None:
        return None
    n, n_move, fixed = lay
    if not reachable(fixed, spec.max_step, DEGENERATE):
        return None
    for x_bounds in (False, True):
        qp = build_qp(spec, n, n_move, fixed, x_bounds)
        z, y, res, status, iters = solve_qp(qp, f"paced repetition of {period_s:g} s")
        x = qp.x_of(z)
        if x_bounds or (x.min() >= -1e-12 and x.max() <= 1 + 1e-12):
            x = np.clip(x, 0.0, 1.0)  # moves a sample by at most KKT_TOL["primal"] (or 1e-12)
            return RepSolution(x, res, qp, z, y, status, iters, x_bounds)
    raise AssertionError("unreachable")


def solve_rep(spec: RepSpec, period_s: float, dt: float) -> np.ndarray | None:
    """x samples (n+1,) of one repetition of ``period_s``, or None if the QP is infeasible."""
    sol = solve_rep_detailed(spec, period_s, dt)
    return None if sol is None else sol.x


def minimum_period(feasible, start_s: float, dt: float, tol_s: float = 0.05) -> float:
    """Shortest period (a whole number of samples, within ``tol_s`` of the true minimum when
    feasibility is monotone) for which ``feasible(period)`` holds, ``start_s`` being infeasible;
    ``feasible`` must depend on the period only through its number of samples round(period/dt).

    Bisection over the number of samples. Feasibility need not be monotone in the period (the
    gimbal limits are nonlinear in x and the strokes are whole samples), so the answer is checked:
    if 0.95× of it is feasible, the search goes on below that one, so that the answer is feasible
    and 0.95× of it is not. Returns ``math.inf`` if nothing up to ~130× ``start_s`` is feasible.
    """
    cache: dict[int, bool] = {}

    def ok(k: int) -> bool:
        if k not in cache:
            cache[k] = bool(feasible(k * dt))
        return cache[k]

    step = max(1, int(tol_s / dt + 1e-9))
    lo = max(1, int(round(start_s / dt)))
    cache[lo] = False
    hi = lo
    for _ in range(12):
        hi = max(hi + 1, math.ceil(hi * 1.5))
        if ok(hi):
            break
        lo = hi
    else:
        return math.inf
    while True:
        while hi - lo > step:
            mid = (lo + hi) // 2
            if ok(mid):
                hi = mid
            else:
                lo = mid
        best = hi * dt
        if not feasible(0.95 * best):
            return best
        # 0.95·best is feasible too: go on below it (it has round(0.95·best/dt) samples)
        hi = int(round(0.95 * best / dt))
        cache[hi] = True
        lo = hi * 2 // 3
        while lo > 0 and ok(lo):
            hi, lo = lo, lo * 2 // 3
