"""Continuous acquisition: samples recorded while the gimbals move, with the encoder lag handled.

Stop-and-go spends most of its time settling. Recording the 100 Hz telemetry while the rig sweeps
gives far more samples per minute, but then *when* each reading was taken matters: the gimbal
encoders and the platform encoder are not latched at the same instant (different ISR / frame
timing, filtering, or a platform that lags mechanically), so in a telemetry row the platform yaw
``φ`` belongs to a slightly earlier time than ``ψ, θ``. At 20°/s a 40 ms lag is ~0.8° of yaw
error — three times the gimbal resolution — and biases the axes.

Model: the row stamped ``t`` holds ``ψ(t), θ(t)`` and ``φ(t − τ)``. This module

* :func:`simulate_telemetry` — the digital twin swept along a jerk-limited ruckig path through
  poses, read at the control rate through :class:`~hil.encoders.EncoderModel` with a known lag τ;
* :func:`compensate` — ``φ`` interpolated to the gimbal timestamps, ``φ̂(t) = φ_row(t + τ)``;
* :func:`estimate_lag` — τ by a 1-D bounded search (golden section, then parabolic polish) on the
  ML objective of the identification of a spread subset of rows: the right τ is the one that makes
  the rows consistent with *some* two-hinge ankle;
* :func:`identify_continuous` — estimate τ, compensate, identify all (decimated) rows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ankle_ocp.model import PatientModel
from hil.encoders import EncoderModel
from hil.twin import ClosedChain
from identification.session import Session
from trajectories.limits import RigLimits
from trajectories.moves import GimbalState, move_to


@dataclass
class Telemetry:
    """Time-stamped encoder telemetry (degrees, seconds)."""

    t_s: np.ndarray
    psi_deg: np.ndarray
    theta_deg: np.ndarray
    phi_deg: np.ndarray

    def session(self, source: str = "telemetry") -> Session:
        return Session(self.psi_deg, self.theta_deg, self.phi_deg, None, self.t_s, source=source)


def sweep_path(poses_deg: np.ndarray, limits: RigLimits | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Jerk-limited path neutral → poses → neutral (rest-to-rest moves, no settling), sampled at the
    control rate: returns t (N,) and (ψ, θ) (N, 2)."""
    lim = limits or RigLimits()
    state = GimbalState.at_rest((0.0, 0.0))
    ts, ps = [np.zeros(1)], [np.zeros((1, 2))]
    t0 = 0.0
    for target in list(np.asarray(poses_deg, float)) + [np.zeros(2)]:
        tr = move_to(state, GimbalState.at_rest(target), lim)
        ts.append(t0 + tr.t[1:])
        ps.append(tr.pos[1:])
        t0 += tr.t[-1]
        state = GimbalState.at_rest(target)
    return np.concatenate(ts), np.vstack(ps)


def _arrival_times(poses_deg: np.ndarray, limits: RigLimits | None = None) -> np.ndarray:
    """Times at which :func:`sweep_path` reaches each pose (and finally neutral), from t = 0."""
    lim = limits or RigLimits()
    state, t0, out = GimbalState.at_rest((0.0, 0.0)), 0.0, [0.0]
    for target in list(np.asarray(poses_deg, float)) + [np.zeros(2)]:
        t0 += move_to(state, GimbalState.at_rest(target), lim).t[-1]
        out.append(t0)
        state = GimbalState.at_rest(target)
    return np.array(out)


def simulate_telemetry(truth: PatientModel, poses_deg: np.ndarray, lag_s: float = 0.04,
                       encoders: EncoderModel | None = None, limits: RigLimits | None = None,
                       seed: int = 0) -> tuple[Telemetry, dict]:
    """Telemetry of a sweep through ``poses_deg`` with the platform reading ``lag_s`` late."""
    enc = encoders or EncoderModel.paper()
    rng = np.random.default_rng(seed)
    t, path = sweep_path(poses_deg, limits)
    if enc.gimbal_counts_per_rev:
        # servo tracking: the gimbals reach each pose only within the firmware's dead band (± half a
        # count, different every run), and move linearly between those errors along the sweep
        knots = _arrival_times(poses_deg, limits)
        h = enc.gimbal_step_deg / 2
        err = rng.uniform(-h, h, (len(knots), 2))
        err[0] = 0.0  # starts at the zeroed neutral pose
        path = path + np.column_stack([np.interp(t, knots, err[:, i]) for i in (0, 1)])
    chain = ClosedChain(truth.ttj_axis_rig(), truth.stj_axis_rig())
    poses = chain.solve_path(path[:, 0], path[:, 1])
    phi = np.array([p.phi_deg for p in poses])
    phi_late = np.interp(t - lag_s, t, phi)  # what the platform encoder reports in the row stamped t
    readings = enc.read(path[:, 0], path[:, 1], phi_late, rng)
    tm = Telemetry(t, readings[:, 0], readings[:, 1], readings[:, 2])
    return tm, {"t_s": t, "psi_deg": path[:, 0], "theta_deg": path[:, 1], "phi_deg": phi,
                "alpha_deg": np.array([p.alpha_deg for p in poses]), "beta_deg": np.array([p.beta_deg for p in poses])}


def compensate(tm: Telemetry, lag_s: float) -> Telemetry:
    """φ interpolated to the gimbal timestamps (``φ̂(t) = φ_row(t + τ)``); rows whose shifted time
    falls outside the record are dropped."""
    t = np.asarray(tm.t_s, float)
    keep = (t + lag_s >= t[0]) & (t + lag_s <= t[-1])
    phi = np.interp(t[keep] + lag_s, t, tm.phi_deg)
    return Telemetry(t[keep], tm.psi_deg[keep], tm.theta_deg[keep], phi)


def _moving_subset(tm: Telemetry, k: int, min_speed_dps: float = 2.0) -> np.ndarray:
    """Indices of up to k rows spread in time, preferring rows taken while moving (where τ matters)."""
    t = tm.t_s
    v = np.hypot(np.gradient(tm.psi_deg, t), np.gradient(tm.theta_deg, t))
    idx = np.flatnonzero(v > min_speed_dps)
    if len(idx) < 8:
        idx = np.arange(len(t))
    return idx[np.unique(np.linspace(0, len(idx) - 1, min(k, len(idx))).round().astype(int))]


def lag_objective(tm: Telemetry, lag_s: float, encoders: EncoderModel | None = None, subset: np.ndarray | None = None,
                  starts_deg=None) -> float:
    """ML objective (½χ²) of the best two-hinge fit to the rows, after compensating a lag ``lag_s``.

    ``starts_deg``: axis starts for the fit (default: the anatomically spread set)."""
    from identification.robust import identify_robust

    c = compensate(tm, lag_s)
    if subset is not None:
        # map the subset (indices of tm) to compensated rows (same timestamps)
        keep = np.isin(np.round(c.t_s, 9), np.round(tm.t_s[subset], 9))
        c = Telemetry(c.t_s[keep], c.psi_deg[keep], c.theta_deg[keep], c.phi_deg[keep])
    res = identify_robust(c.session("lag search"), encoders, loss="l2", starts_deg=starts_deg)
    lag_objective.last = res  # type: ignore[attr-defined]
    return float(res.objective)


def estimate_lag(tm: Telemetry, encoders: EncoderModel | None = None, bounds_s: tuple[float, float] = (-0.1, 0.2),
                 n_rows: int = 120, tol_s: float = 5e-4) -> dict:
    """τ̂ minimising :func:`lag_objective` on a spread subset of the moving rows (golden section).

    The first evaluation (τ = 0) searches the full set of starts; later ones warm-start from it.
    """
    sub = _moving_subset(tm, n_rows)
    lag_objective(tm, 0.0, encoders, sub)
    m = lag_objective.last.model  # type: ignore[attr-defined]
    start = ((m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg),)
    f = lambda tau: lag_objective(tm, tau, encoders, sub, start)  # noqa: E731
    a, b = bounds_s
    # coarse scan first (the objective can have shallow local dips at |τ| ≫ true lag)
    grid = np.linspace(a, b, 11)
    vals = [f(x) for x in grid]
    i = int(np.argmin(vals))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    evals = len(grid) + 3
    while b - a > tol_s:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
        evals += 1
    tau = 0.5 * (a + b)
    return {"lag_s": tau, "objective": min(fc, fd), "evaluations": evals, "rows_used": len(sub)}


def identify_continuous(tm: Telemetry, encoders: EncoderModel | None = None, *, lag_s: float | None = None,
                        max_rows: int = 600, estimator: str = "ml") -> dict:
    """Estimate (unless given) and compensate the lag, then identify on up to ``max_rows`` rows.

    Rows are decimated evenly in time; consecutive 100 Hz rows share most of their quantisation
    error, so a few hundred spread rows carry nearly all the information.
    """
    from identification.robust import identify_robust

    est = estimate_lag(tm, encoders) if lag_s is None else {"lag_s": float(lag_s)}
    c = compensate(tm, est["lag_s"])
    idx = np.unique(np.linspace(0, len(c.t_s) - 1, min(max_rows, len(c.t_s))).round().astype(int))
    s = Session(c.psi_deg[idx], c.theta_deg[idx], c.phi_deg[idx], None, c.t_s[idx], source="continuous")
    res = identify_robust(s, encoders, loss="l2", estimator=estimator)
    res.model.extra["fit"]["acquisition"] = {"mode": "continuous", "lag_s": est["lag_s"], "rows": len(idx),
                                             "lag_estimated": lag_s is None}
    return {"lag": est, "identification": res, "rows": len(idx)}
