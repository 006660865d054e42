"""Time-optimal jerk-limited path parameterisation of one rest-to-rest stroke: a CasADi OCP, Ipopt.

Declarative in the spirit of rockit: the path parameter s(t) is a triple integrator with states
(s, ṡ, s̈) and the path jerk s⃛ as piecewise-constant control on N intervals of equal, free length
h = T/N; the dynamics are integrated exactly. Minimise T subject to, at every node,

* gimbal velocity     ``q'(s) ṡ``                               ∈ ±v_max
* gimbal acceleration ``q''(s) ṡ² + q'(s) s̈``                   ∈ ±a_max
* gimbal jerk         ``q'''(s) ṡ³ + 3 q''(s) ṡ s̈ + q'(s) s⃛``   ∈ ±j_max (both ends of each interval)
* joint speed         ``(α', β')(s) ṡ``                          ∈ ±cap
* end-range speed     ``±(α', β')(s) ṡ ≤ floor + gain·(distance to the ROM's end ahead)``
* rest at both ends, ṡ ≥ 0.

The path enters only through Chebyshev coefficients of α, β and q', q'', q''' (parameters of the NLP), so a
single solver per (N, degree) is built once per process and reused by every stroke, every
exercise and every patient; identical strokes are solved once by the planner, and a re-solve
(tightened margin) is warm-started from the previous primal-dual solution.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from casadi.tools import entry, struct_symMX

from ankle_ocp.errors import SolverFailure
from ankle_ocp.limits import RigLimits
from ankle_ocp.rom import EndRange
from trajectories.bounds import ToppraProfile
from trajectories.paths import PathFit

DEFAULT_N = 100
JERK_REG = 1e-9


@dataclass
class StrokeProfile:
    """Solution of the OCP: node states and the interval jerks of s(t) (exact cubic in between)."""

    T: float
    s: np.ndarray
    sd: np.ndarray
    sdd: np.ndarray
    jerk: np.ndarray  #: (N,)
    iterations: int = 0
    solve_time_s: float = 0.0
    warm: dict | None = None

    @property
    def N(self) -> int:
        return len(self.jerk)

    def at_times(self, times: np.ndarray, T_target: float | None = None) -> np.ndarray:
        """s at the given times, with the profile time-stretched to ``T_target`` (≥ T) if given."""
        times = np.asarray(times, dtype=float)
        scale = 1.0 if T_target is None else self.T / T_target
        tau = np.clip(times * scale, 0.0, self.T)
        h = self.T / self.N
        k = np.minimum((tau / h).astype(int), self.N - 1)
        d = tau - k * h
        return self.s[k] + self.sd[k] * d + self.sdd[k] * d ** 2 / 2 + self.jerk[k] * d ** 3 / 6


def _node_function(D: int) -> ca.Function:
    """Path constraints at one node, scaled: velocity, joint speed, acceleration, and jerk with the
    jerk of the interval before (jb) and after (ja) the node in [−1, 1]; then the end-range speed
    toward each joint's upper and lower end, ≤ 1."""
    nb = D + 1
    s, v, a, jb, ja = (ca.SX.sym(n) for n in ("s", "v", "a", "jb", "ja"))
    C0, C1 = ca.SX.sym("C0", 2, nb), ca.SX.sym("C1", 4, nb)
    C2, C3 = ca.SX.sym("C2", 2, nb), ca.SX.sym("C3", 2, nb)
    lim = ca.SX.sym("lim", 13)  # vmax(2), amax(2), jmax(2), cap, lo(2), hi(2), floor, gain
    x = 2 * s - 1
    b = [ca.SX(1), x]
    for _ in range(2, nb):
        b.append(2 * x * b[-1] - b[-2])
    B = ca.vertcat(*b[:nb])
    d0, d1, d2, d3 = ca.mtimes(C0, B), ca.mtimes(C1, B), ca.mtimes(C2, B), ca.mtimes(C3, B)
    q1 = d1[:2]
    vmax, amax, jmax, cap = lim[0:2], lim[2:4], lim[4:6], lim[6]
    lo, hi, floor, gain = lim[7:9], lim[9:11], lim[11], lim[12]
    base = d3 * v ** 3 + 3 * d2 * v * a
    jv = d1[2:] * v
    out = ca.vertcat(
        q1 * v / vmax,
        jv / cap,
        (d2 * v ** 2 + q1 * a) / amax,
        (base + q1 * jb) / jmax,
        (base + q1 * ja) / jmax,
        (jv - gain * (hi - d0)) / floor,
        (-jv - gain * (d0 - lo)) / floor,
    )
    return ca.Function("node", [s, v, a, jb, ja, ca.vec(C0), ca.vec(C1), ca.vec(C2), ca.vec(C3), lim], [out])


N_NODE_G = 10     #: two-sided rows per node
N_NODE_END = 4    #: one-sided (≤ 1) end-range rows per node


@lru_cache(maxsize=None)
def _variables(N: int) -> struct_symMX:
    """The decision variables by name: duration, node states and interval jerks of s(t)."""
    return struct_symMX([entry("T"), entry("s", shape=N + 1), entry("sd", shape=N + 1), entry("sdd", shape=N + 1),
                         entry("jerk", shape=N)])


@lru_cache(maxsize=None)
def _parameters(D: int) -> struct_symMX:
    """The parameters by name: Chebyshev coefficients of the path's first three derivatives, and the limits."""
    nb = D + 1
    return struct_symMX([entry("C0", shape=2 * nb), entry("C1", shape=4 * nb), entry("C2", shape=2 * nb),
                         entry("C3", shape=2 * nb), entry("vmax", shape=2), entry("amax", shape=2),
                         entry("jmax", shape=2), entry("cap"), entry("lo", shape=2), entry("hi", shape=2),
                         entry("floor"), entry("gain")])


@lru_cache(maxsize=None)
def _solver(N: int, D: int) -> tuple[ca.Function, dict]:
    w, p = _variables(N), _parameters(D)
    T, s, v, a, j = w["T"], w["s"], w["sd"], w["sdd"], w["jerk"]
    h = T / N
    # exact triple-integrator steps
    dyn = ca.vertcat(
        s[1:] - (s[:-1] + v[:-1] * h + a[:-1] * h ** 2 / 2 + j * h ** 3 / 6),
        v[1:] - (v[:-1] + a[:-1] * h + j * h ** 2 / 2),
        a[1:] - (a[:-1] + j * h),
    )
    node = _node_function(D).map(N + 1, "serial")
    jb = ca.vertcat(j[0], j)      # interval before each node (node 0: its own first interval)
    ja = ca.vertcat(j, j[N - 1])  # interval after each node (node N: the last interval)
    lim = ca.vertcat(p["vmax"], p["amax"], p["jmax"], p["cap"], p["lo"], p["hi"], p["floor"], p["gain"])
    G = node(s.T, v.T, a.T, jb.T, ja.T, p["C0"], p["C1"], p["C2"], p["C3"], lim)
    g = ca.vertcat(dyn, ca.vec(G))
    f = T + JERK_REG * h * ca.sumsqr(j)
    nlp = {"x": w.cat, "p": p.cat, "f": f, "g": g}
    opts = {"expand": True, "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.max_iter": 500,
            "ipopt.tol": 1e-9, "ipopt.acceptable_tol": 1e-6, "ipopt.mu_strategy": "adaptive"}
    solver = ca.nlpsol("stroke_ocp", "ipopt", nlp, opts)
    node_lb = np.tile(np.r_[-np.ones(N_NODE_G), np.full(N_NODE_END, -np.inf)], N + 1)
    lbg = np.concatenate([np.zeros(3 * N), node_lb])
    ubg = np.concatenate([np.zeros(3 * N), np.ones((N_NODE_G + N_NODE_END) * (N + 1))])
    lbx, ubx = w(-np.inf), w(np.inf)
    lbx["T"], ubx["T"] = 1e-3, 1e4
    lbx["s"], ubx["s"] = 0.0, 1.0
    lbx["sd"] = 0.0  # ṡ ≥ 0
    # rest-to-rest: s(0) = 0, s(T) = 1, ṡ = s̈ = 0 at both ends
    for name, k, val in (("s", 0, 0.0), ("s", N, 1.0), ("sd", 0, 0.0), ("sd", N, 0.0), ("sdd", 0, 0.0), ("sdd", N, 0.0)):
        lbx[name, k] = ubx[name, k] = val
    return solver, {"lbx": np.asarray(lbx.cat).ravel(), "ubx": np.asarray(ubx.cat).ravel(), "lbg": lbg, "ubg": ubg}


def solver_for(N: int, D: int) -> tuple[ca.Function, dict]:
    """The cached Ipopt solver for N intervals and Chebyshev degree D (built on first use)."""
    return _solver(int(N), int(D))


def _guess_from_toppra(prof: ToppraProfile, N: int, stretch: float = 1.1) -> np.ndarray:
    T0 = prof.duration * stretch
    t = np.linspace(0.0, T0, N + 1)
    s, sd = prof.at_times(t / stretch)
    sd = sd / stretch
    h = T0 / N
    a = np.gradient(sd, h)
    a[0] = a[-1] = 0.0
    j = np.diff(a) / h
    s[0], s[-1], sd[0], sd[-1] = 0.0, 1.0, 0.0, 0.0
    return _pack(N, T=T0, s=s, sd=sd, sdd=a, jerk=j)


def _pack(N: int, **values) -> np.ndarray:
    """The flat decision vector from its named parts."""
    x = _variables(N)(0)
    for name, value in values.items():
        x[name] = value
    return np.asarray(x.cat).ravel()


def solve_stroke(fit: PathFit, limits: RigLimits, speed_cap_dps: float, guess: ToppraProfile | StrokeProfile,
                 *, N: int = DEFAULT_N, scale: float = 1.0, what: str = "stroke",
                 end_range: tuple[EndRange, tuple] | None = None) -> StrokeProfile:
    """Minimum-time jerk-limited profile of one rest-to-rest stroke (limits multiplied by ``scale``);
    ``end_range`` = (EndRange, ((lo, hi) of α, (lo, hi) of β)) slows it toward the ROM's ends."""
    solver, b = solver_for(N, fit.degree)
    p = _parameters(fit.degree)(0)
    er, bounds = end_range if end_range is not None else (EndRange(1e3, 0.0), ((-1e3, 1e3), (-1e3, 1e3)))
    p["C0"] = fit.derivative_coefs(0)[2:].ravel(order="F")
    p["lo"], p["hi"] = [bd[0] for bd in bounds], [bd[1] for bd in bounds]
    p["floor"], p["gain"] = er.floor_dps * scale, er.gain_per_s * scale
    p["C1"] = fit.derivative_coefs(1).ravel(order="F")
    p["C2"] = fit.derivative_coefs(2)[:2].ravel(order="F")
    p["C3"] = fit.derivative_coefs(3)[:2].ravel(order="F")
    p["vmax"], p["amax"], p["jmax"] = limits.vmax * scale, limits.amax * scale, limits.jmax * scale
    p["cap"] = speed_cap_dps * scale
    p = np.asarray(p.cat).ravel()
    kw = dict(p=p, **b)
    if isinstance(guess, StrokeProfile) and guess.warm is not None and guess.N == N:
        kw.update(guess.warm)
    else:
        kw["x0"] = _guess_from_toppra(guess, N) if isinstance(guess, ToppraProfile) else _pack(
            N, T=guess.T, s=guess.s, sd=guess.sd, sdd=guess.sdd, jerk=guess.jerk)
    t0 = time.perf_counter()
    sol = solver(**kw)
    dt = time.perf_counter() - t0
    stats = solver.stats()
    if not stats.get("success", False) and stats.get("return_status") not in ("Solved_To_Acceptable_Level",):
        raise SolverFailure(f"Ipopt failed on the {what} ({stats.get('return_status')}, "
                            f"{stats.get('iter_count')} iterations; N={N}, degree {fit.degree})")
    w = np.asarray(sol["x"]).ravel()
    x = _variables(N)(w)
    T, s, v, a, j = (np.asarray(x[k]).ravel() for k in ("T", "s", "sd", "sdd", "jerk"))
    T = float(T[0])
    warm = {"x0": w, "lam_x0": np.asarray(sol["lam_x"]).ravel(), "lam_g0": np.asarray(sol["lam_g"]).ravel()}
    if not math.isfinite(T):
        raise SolverFailure(f"Ipopt returned a non-finite duration for the {what}")
    return StrokeProfile(T, s, v, a, j, int(stats.get("iter_count", 0)), dt, warm)
