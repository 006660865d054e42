"""Identification from a continuous session: rows recorded while the gimbals move, lag handled.

A continuous session (``ankle-ocp acquire --continuous``, comment ``# acquisition: continuous``)
holds every 100 Hz telemetry row of a sweep, stamped with the rig's telemetry clock ``t_s``. Then
*when* each reading was taken matters: the platform encoder and the gimbal encoders need not be
latched at the same instant (the passive platform following the gimbals late through foot and
strap compliance, filtering, frame timing), so in a row the platform yaw ``φ`` belongs to a
slightly earlier time than ``ψ, θ``. At 20°/s a 40 ms lag is ~0.8° of yaw error — three times the
gimbal resolution — and biases the axes.

Model: the row stamped ``t`` holds ``ψ(t), θ(t)`` and ``φ(t − τ)``.

* :func:`compensate` — ``φ`` interpolated to the gimbal timestamps, ``φ̂(t) = φ_row(t + τ)``;
* :func:`estimate_lag` — τ by a coarse scan then a golden-section search on the ML objective of
  the identification of a spread subset of the moving rows (the right τ is the one that makes the
  rows consistent with *some* two-hinge ankle), with a local (sandwich) sd;
* :func:`identify_continuous` — estimate τ, compensate, identify every row (the global search on
  a few hundred spread rows, then one polish on all; consecutive 100 Hz rows share much of their
  quantisation error, but the extra rows still lower the error, so all are used), with the rest
  offset of gimbals that wait inside a count (:func:`rest_directions`) and an uncertainty that allows for unequal, correlated row errors
  (:func:`sandwich_covariance`, O(n) through :mod:`identification.row_blocks`);
* :func:`identify_session` — the same from a session read from CSV, checked first (``t_s`` present
  and increasing, enough rows), recording ``fit.acquisition`` in the model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp import kinematics as kin
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.errors import BadInput, SolverFailure
from ankle_ocp.formats.session import CONTINUOUS, Session
from identification import information as info, robust
from identification.fit import check_excitation
from identification.information import repeat_groups
from identification.layout import layout
from identification.robust import identify_robust
from identification.row_blocks import eliminate_own, row_blocks

#: fewer rows than this cannot be a continuous session worth a lag estimate (0.5 s at 100 Hz)
MIN_ROWS = 50
#: rows identified after the lag is compensated (spread evenly in time): all of a one-minute
#: session (the row blocks keep the fit and its sandwich O(n))
DEFAULT_MAX_ROWS = 12_000
#: the global search over the anatomical starts runs on this many spread rows; the winner is then
#: polished on all the rows used
SEARCH_ROWS = 300
#: lags searched (s): the platform may also lead (negative)
LAG_BOUNDS_S = (-0.1, 0.2)
#: row errors allowed to be correlated up to this long apart (s; Bartlett window of the sandwich):
#: a gimbal waiting at a turning point or a pose holds one count, and one rest error, for ~1 s
CORRELATION_WINDOW_S = 2.0


#: servo rest while sweeping: a gimbal whose reading stays this long (s) in one count rests at the
#: edge it entered by (the firmware cuts the motor within half a count of a slow or stopped command)
REST_RUN_S = 0.25
#: one that leaves its count this fast moves through it (reading error uniform); log-linear between
MOVING_RUN_S = 0.0625
#: ``identify_continuous`` (default ``max_rest_weight=MAX_REST_WEIGHT``) refits without the rows
#: whose rest weight exceeds this on either gimbal: their rest error is not the s·δ of the model
#: (the coast differs from pose to pose and repeats on every pass), and such rows can bias the axes
#: by several reported sd ...
MAX_REST_WEIGHT = 0.5
#: ... if at least this share of the rows remains (a grid or small-pattern sweep holds one gimbal on
#: most rows: then every row is used)
MIN_KEPT_FRACTION = 0.15
#: ... and if their fit's sandwich sd is at most this multiple of the all-row fit's
CALM_SD_RATIO = 2.0
#: a fit that kept more than this share of rows with a gimbal waiting in its count says its sd may be
#: optimistic: the s·δ rest model does not capture such rows, and their error aliases into the axes
RESTING_CAUTION_SHARE = 0.5


@dataclass
class Telemetry:
    """Time-stamped encoder telemetry (degrees, seconds)."""

    t_s: np.ndarray
    psi_deg: np.ndarray
    theta_deg: np.ndarray
    phi_deg: np.ndarray

    def session(self, source: str = "telemetry") -> Session:
        return Session(self.psi_deg, self.theta_deg, self.phi_deg, None, self.t_s, source=source)

    def rows(self, idx: np.ndarray) -> "Telemetry":
        return Telemetry(self.t_s[idx], self.psi_deg[idx], self.theta_deg[idx], self.phi_deg[idx])


def _inside(t: np.ndarray, lag_s: float) -> np.ndarray:
    """Rows whose shifted time ``t + lag_s`` lies inside the record."""
    return (t + lag_s >= t[0]) & (t + lag_s <= t[-1])


def compensate(tm: Telemetry, lag_s: float) -> Telemetry:
    """φ interpolated to the gimbal timestamps (``φ̂(t) = φ_row(t + τ)``); rows whose shifted time
    falls outside the record are dropped."""
    t = np.asarray(tm.t_s, float)
    keep = _inside(t, lag_s)
    phi = np.interp(t[keep] + lag_s, t, tm.phi_deg)
    return Telemetry(t[keep], tm.psi_deg[keep], tm.theta_deg[keep], phi)


def spread_rows(n: int, k: int) -> np.ndarray:
    """Indices of up to ``k`` of ``n`` rows, evenly spread."""
    return np.unique(np.linspace(0, n - 1, min(k, n)).round().astype(int))


def _moving_subset(tm: Telemetry, k: int, min_speed_dps: float = 2.0) -> np.ndarray:
    """Indices of up to k rows spread in time, preferring rows taken while moving (where τ matters)."""
    t = tm.t_s
    v = np.hypot(np.gradient(tm.psi_deg, t), np.gradient(tm.theta_deg, t))
    idx = np.flatnonzero(v > min_speed_dps)
    if len(idx) < 8:
        idx = np.arange(len(t))
    return idx[spread_rows(len(idx), k)]


def _fit_at_lag(tm: Telemetry, lag_s: float, encoders, subset: np.ndarray | None, starts_deg, side: str,
                directions: np.ndarray | None = None):
    t = np.asarray(tm.t_s, float)
    keep = _inside(t, lag_s)
    sel = np.flatnonzero(keep) if subset is None else np.asarray(subset)[keep[subset]]
    rows = Telemetry(t[sel], tm.psi_deg[sel], tm.theta_deg[sel], np.interp(t[sel] + lag_s, t, tm.phi_deg))
    res = identify_robust(rows.session("lag search"), encoders, loss="l2", starts_deg=starts_deg, side=side,
                          directions=None if directions is None else directions[sel])
    return res, rows, sel


def lag_objective(tm: Telemetry, lag_s: float, encoders=None, subset: np.ndarray | None = None,
                  starts_deg=None, side: str = "right", directions: np.ndarray | None = None) -> float:
    """ML objective (½χ²) of the best two-hinge fit to the rows, after compensating a lag ``lag_s``.

    ``starts_deg``: axis starts for the fit (default: the anatomically spread set); ``directions``:
    the rows' rest-offset multipliers (:func:`rest_directions`), None for no rest offsets."""
    return float(_fit_at_lag(tm, lag_s, encoders, subset, starts_deg, side, directions)[0].objective)


def estimate_lag(tm: Telemetry, encoders=None, bounds_s: tuple[float, float] = LAG_BOUNDS_S,
                 n_rows: int = 120, tol_s: float = 5e-4, side: str = "right", rest: bool = False) -> dict:
    """τ̂ minimising :func:`lag_objective` on a spread subset of the moving rows.

    The first evaluation (τ = 0) searches the full set of starts; later ones warm-start from it.
    A coarse scan over ``bounds_s`` first (the objective can have shallow local dips far from the
    true lag), then golden section in the best bracket. ``lag_sd_s``: the sandwich sd
    (:func:`sandwich_covariance`) of the fit at τ̂ with τ as one more shared unknown; a local
    figure that understates the lag's true spread.
    ``rest``: fit the gimbals' rest offsets too (:func:`rest_directions`; off by default: the
    moving rows the search uses hardly rest, and fitting it there biases τ̂).
    """
    sub = _moving_subset(tm, n_rows)
    step = (encoders or EncoderModel.paper()).gimbal_step_deg
    dirs = rest_directions(tm, step) if rest and step else None
    m = _fit_at_lag(tm, 0.0, encoders, sub, None, side, dirs)[0].model
    start = ((m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg),)
    seen: dict[float, float] = {}

    def f(tau: float) -> float:
        if tau not in seen:
            seen[tau] = lag_objective(tm, tau, encoders, sub, start, side, dirs)
        return seen[tau]

    a, b = bounds_s
    grid = np.linspace(a, b, 11)
    vals = [f(x) for x in grid]
    i = int(np.argmin(vals))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol_s:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    tau = 0.5 * (a + b)
    f0 = f(tau)
    # sd: the sandwich of the fit at τ̂ with τ as a fifth shared unknown (∂r/∂τ = ∂r/∂φ · dφ/dt)
    res, rows, sel = _fit_at_lag(tm, tau, encoders, sub, start, side, dirs)
    d_phi = _phi_rate(tm, rows.t_s + tau)
    cov, _ = sandwich_covariance(rows, res, encoders, None if dirs is None else dirs[sel],
                                 extra=_phi_jacobian(rows, res, encoders, None if dirs is None else dirs[sel])
                                 * d_phi[:, None, None])
    sd = math.sqrt(cov[4, 4]) if cov[4, 4] > 0 else math.nan
    return {"lag_s": float(tau), "lag_sd_s": sd, "objective": f0, "evaluations": len(seen), "rows_used": len(sub)}


def _phi_rate(tm: Telemetry, t_query: np.ndarray, half_window_s: float = 0.05) -> np.ndarray:
    """dφ/dt (rad/s) of the recorded platform yaw at ``t_query``, a central difference over ±50 ms
    (the 100 Hz rows are quantised: a one-row difference is mostly a count step)."""
    t = np.asarray(tm.t_s, float)
    hi = np.interp(t_query + half_window_s, t, tm.phi_deg)
    lo = np.interp(t_query - half_window_s, t, tm.phi_deg)
    return np.radians(hi - lo) / (2 * half_window_s)


def rest_directions(tm: Telemetry, step_deg: float) -> np.ndarray:
    """(n, 2) multiplier of each gimbal's rest offset per row: s·w with s = ±1 the side the gimbal
    entered its current count from (0 in the first count: the zeroed start) and w the weight of
    the edge-rest model, 1 for a count held at least :data:`REST_RUN_S`, 0 for one left within
    :data:`MOVING_RUN_S`, log-linear between.

    While sweeping, a gimbal that moves slowly or waits (time-synchronised moves, the turning
    points, a pose that keeps one gimbal still) sits near the entry edge of its count: reading −
    true ≈ s·δ (δ a fraction of a count) over many consecutive rows; one that moves fast is read
    with a uniform quantisation error. ``identify`` estimates δ per gimbal with the axes.
    """
    t = np.asarray(tm.t_s, float)
    n = len(t)
    out = np.zeros((n, 2))
    if not step_deg or n < 2:
        return out
    span = math.log(REST_RUN_S / MOVING_RUN_S)
    for g, x in enumerate((tm.psi_deg, tm.theta_deg)):
        c = np.round(np.asarray(x, float) / step_deg).astype(int)
        first = np.r_[0, np.flatnonzero(np.diff(c)) + 1]          # first row of each run of one count
        end = np.r_[first[1:], n]                                 # one past its last row
        for a, b in zip(first[1:], end[1:]):                      # (not the zeroed start count)
            held = max(t[min(b, n - 1)] - t[a], 1e-9)             # time in the count
            w = min(1.0, max(0.0, math.log(held / MOVING_RUN_S) / span))
            out[a:b, g] = np.sign(c[a] - c[a - 1]) * w
    return out


def _solution(tm: Telemetry, res, encoders, directions: np.ndarray | None):
    """(x, p) of :func:`identification.robust.identify_robust`'s NLP for the fit ``res`` of rows ``tm``,
    with the reported representative of each axis and its joint angles (R(T, α)·R(S, β) are the
    same rotations, so the residuals are the solver's)."""
    enc = encoders or EncoderModel.paper()
    m = res.model
    n = len(tm.t_s)
    ang = np.array([*kin.angles_from_axis(m.ttj_axis_rig()), *kin.angles_from_axis(m.stj_axis_rig())], float)
    q = np.radians(np.column_stack([res.alpha_deg, res.beta_deg])).reshape(-1)
    dirs = np.zeros((n, 2)) if directions is None else np.asarray(directions, float)
    b = np.radians(m.extra["fit"].get("play_deg") or [0.0, 0.0]) if directions is not None else np.zeros(0)
    meas = np.radians(np.column_stack([tm.psi_deg, tm.theta_deg, tm.phi_deg]))
    lay = layout(robust.decision_entries, n, directions is not None)
    x = np.empty(lay.size)
    x[lay["axes"]], x[lay["q"]] = ang, q
    if "play" in lay:
        x[lay["play"]] = b
    return x, robust.pack(n, meas, np.radians(enc.sigma_deg()), dirs)


def _parts(n: int, x: np.ndarray, p: np.ndarray, directions) -> tuple:
    """(axes, q (n, 2), play or None, meas (n, 3), sigma) of :func:`_solution`'s vectors."""
    lay, par = layout(robust.decision_entries, n, directions is not None), layout(robust.parameter_entries, n)
    return (x[lay["axes"]], x[lay["q"]].reshape(n, 2), x[lay["play"]] if "play" in lay else None,
            p[par["meas"]].reshape(n, 3), p[par["sigma"]])


def _phi_jacobian(tm: Telemetry, res, encoders, directions: np.ndarray | None) -> np.ndarray:
    """(n, 3, 1) ∂r_i/∂φ_i (whitened residual per radian of platform reading)."""
    n = len(tm.t_s)
    axes, q, play, meas, sig = _parts(n, *_solution(tm, res, encoders, directions), directions)
    meas = meas.copy()
    if directions is not None:
        meas[:, :2] -= np.asarray(directions, float) * play
    Jm = info.measurement_jacobian(res.estimator).map(n, "serial")(axes, q.T, meas.T, sig)
    return np.asarray(Jm).reshape(3, n, 3).transpose(1, 0, 2)[:, :, 2:3]


def sandwich_covariance(tm: Telemetry, res, encoders, directions: np.ndarray | None,
                        max_lag: int | None = None, extra: np.ndarray | None = None, cells: bool = True
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Covariance of the rig-frame axis angles that does not assume independent, equal rows.

    The least-squares estimate moves by δx = −(JᵀJ)⁻¹Jᵀε; its shared part is a sum of per-row terms
    u_i = S⁻¹J̃_iᵀε_i (:mod:`identification.row_blocks`: J̃_i is row i's sensitivity with what its
    own α_i, β_i absorb projected out, S = ΣJ̃_iᵀJ̃_i; the residual r_i stands in for ε_i). Cov =
    Σ_i u_i u_iᵀ + Σ_{ℓ=1..L} (1 − ℓ/(L+1)) Σ_i (u_i u_{i+ℓ}ᵀ + u_{i+ℓ} u_iᵀ): heteroscedasticity- and
    autocorrelation-consistent (Newey-West, Bartlett window in time order). The window spans
    :data:`CORRELATION_WINDOW_S` of rows (``max_lag`` rows if given), whatever the row spacing.
    ``extra`` (n, 3, k): the residuals' derivatives with respect to k more shared unknowns (e.g.
    the lag), appended to the fit's. O(n) in time and memory (6,000 rows in a fraction of a second).

    ``cells`` (default): rows read with the same gimbal counts are one cluster as well, whenever
    they were recorded: a sweep that comes back to a pose (forward, back, forward) re-reads the
    same rest and quantisation errors seconds later, beyond any time window (as a revisited pose
    in stop-and-go, :func:`identification.information.repeat_groups`). The covariance is then
    two-way clustered (Cameron, Gelbach & Miller 2011): window + cells − the pairs both count,
    clipped to positive semi-definite. The time window alone misses these re-reads and understates
    the sd.
    Returns (covariance of the four rig-frame axis angles then the k extras, the four angles).
    """
    n = len(tm.t_s)
    axes, q, play, meas, sig = _parts(n, *_solution(tm, res, encoders, directions), directions)
    r, Js, Jq = row_blocks(axes, q, meas, sig, res.estimator, directions, play)
    k = 0 if extra is None else extra.shape[2]
    if k:
        Js = np.concatenate([Js, np.asarray(extra, float).reshape(n, 3, k)], axis=2)
    Jt = eliminate_own(Js, Jq)
    S = np.einsum("nip,niq->pq", Jt, Jt)
    keep = np.r_[0:4, Js.shape[2] - k:Js.shape[2]]
    try:
        Si = np.linalg.inv(S)
    except np.linalg.LinAlgError:
        Si = np.linalg.pinv(S)
    u = np.einsum("np,kp->nk", np.einsum("nip,ni->np", Jt, r), Si[keep])      # (n, 4 + k) per-row terms
    if max_lag is None:
        spacing = float(np.median(np.diff(tm.t_s))) if n > 1 else 1.0
        max_lag = max(1, int(round(CORRELATION_WINDOW_S / max(spacing, 1e-6))))
    cov = u.T @ u
    both = u.T @ u                    # pairs the window and the cells both count (the diagonal, then same-cell lags)
    cell = None
    if cells:
        cell = repeat_groups(np.column_stack([tm.psi_deg, tm.theta_deg]))
    for lag in range(1, min(max_lag, n - 1) + 1):
        w = 1 - lag / (max_lag + 1)
        c = u[lag:].T @ u[:-lag]
        cov += w * (c + c.T)
        if cell is not None:
            same = (cell[lag:] == cell[:-lag]).astype(float)
            c = (u[lag:] * same[:, None]).T @ u[:-lag]
            both += w * (c + c.T)
    if cell is not None:
        U = np.zeros((int(cell.max()) + 1, u.shape[1]))
        np.add.at(U, cell, u)
        cov = cov + U.T @ U - both                     # two-way: time window ∪ same count cell
        ev, V = np.linalg.eigh(0.5 * (cov + cov.T))
        cov = (V * np.clip(ev, 0.0, None)) @ V.T       # the two-way estimate need not be PSD
    return cov, axes


def _axis_sd(cov: np.ndarray, ang: np.ndarray) -> dict[str, float]:
    """sd (deg) of each axis direction from the covariance of the rig-frame axis angles ``ang``."""
    return {"ttj": info.axis_uncertainty((ang[0], ang[1]), cov[:2, :2]).sd_deg,
            "stj": info.axis_uncertainty((ang[2], ang[3]), cov[2:4, 2:4]).sd_deg}


def _set_uncertainty(res, cov: np.ndarray, ang: np.ndarray) -> None:
    """Report ``cov`` (rig-frame axis angles ``ang``) as the uncertainty of ``res``."""
    ut = info.axis_uncertainty((ang[0], ang[1]), cov[:2, :2])
    us = info.axis_uncertainty((ang[2], ang[3]), cov[2:, 2:])
    res.sd_deg = {"ttj": ut.sd_deg, "stj": us.sd_deg}
    res.ci95_deg = {"ttj": ut.ci95_deg, "stj": us.ci95_deg}
    res.cov_axes_rad2 = cov
    res.model = m = replace(res.model, ttj_ci95_deg=ut.ci95_deg, stj_ci95_deg=us.ci95_deg)
    m.extra["ttj_extra"]["sd_deg"], m.extra["stj_extra"]["sd_deg"] = ut.sd_deg, us.sd_deg
    m.extra["covariance_axes_deg2"] = np.degrees(np.degrees(cov)).round(9).tolist()


def identify_continuous(tm: Telemetry, encoders=None, *, lag_s: float | None = None,
                        max_rows: int = DEFAULT_MAX_ROWS, estimator: str = "ml", side: str = "right",
                        rest: bool = True, uncertainty: str = "sandwich", source: str = "continuous",
                        lag_in_covariance: bool = True, max_rest_weight: float | None = MAX_REST_WEIGHT) -> dict:
    """Estimate (unless given) and compensate the lag, then identify on up to ``max_rows`` rows.

    ``rest``: estimate each gimbal's rest offset on the rows where it rests (:func:`rest_directions`).
    ``max_rest_weight`` (default :data:`MAX_REST_WEIGHT`; None = keep every row): after the fit on
    every row, refit from its solution without the rows where a gimbal waits in its count, if at
    least :data:`MIN_KEPT_FRACTION` of the rows remain and their fit's sandwich sd is at most
    :data:`CALM_SD_RATIO` × the all-row one (``fit.acquisition.rest_rows_excluded``; 0 = every row
    kept).
    ``lag_in_covariance``: with an estimated lag, the sandwich treats τ as one more shared unknown
    (the axes' sd then includes what the lag's uncertainty does to them).
    ``uncertainty``: ``sandwich`` (default, :func:`sandwich_covariance`) or ``independent`` (the
    Gauss-Newton covariance scaled by χ²/dof, as for stop-and-go samples). Returns
    ``{"lag": {...}, "identification": Identification, "rows": rows used}``; the model's
    ``fit.acquisition`` records the mode, the lag (its sd and the search's evaluations when
    estimated), the rows used and recorded, the rest offsets and how the uncertainty was computed.
    """
    if uncertainty not in ("sandwich", "independent"):
        raise ValueError(uncertainty)
    est = estimate_lag(tm, encoders, side=side) if lag_s is None else {"lag_s": float(lag_s)}
    c = compensate(tm, est["lag_s"])
    idx = spread_rows(len(c.t_s), max_rows)
    used = c.rows(idx)
    enc = encoders or EncoderModel.paper()
    dirs = rest_directions(c, enc.gimbal_step_deg)[idx] if rest and enc.gimbal_step_deg else None
    starts = None
    if len(idx) > SEARCH_ROWS:       # global search on spread rows, then one polish on all of them
        sub = spread_rows(len(idx), SEARCH_ROWS)
        s0 = identify_robust(used.rows(sub).session(source), enc, loss="l2", estimator=estimator, side=side,
                             directions=None if dirs is None else dirs[sub]).model
        starts = ((s0.theta_z_deg, s0.theta_y_deg, s0.phi_z_deg, s0.phi_y_deg),)
    res = identify_robust(used.session(source), enc, loss="l2", estimator=estimator, side=side, directions=dirs,
                          starts_deg=starts)

    def robust_cov(u: Telemetry, r, dr):
        """Sandwich covariance (axes + δ) and the axis angles of fit ``r`` on rows ``u``."""
        # an estimated lag is a fifth shared unknown of the same data: the axes' covariance is
        # marginalised over it (∂r/∂τ = ∂r/∂φ · dφ/dt), not taken at τ̂ as if τ were known
        extra = (_phi_jacobian(u, r, enc, dr) * _phi_rate(tm, u.t_s + est["lag_s"])[:, None, None]
                 if lag_s is None and lag_in_covariance else None)
        return sandwich_covariance(u, r, enc, dr, extra=extra)

    sandwich = robust_cov(used, res, dirs) if uncertainty == "sandwich" else None
    excluded = 0
    if dirs is not None and max_rest_weight is not None:
        # rows where a gimbal waits in its count carry a rest error the s·δ model describes poorly
        # (the coast differs from pose to pose and repeats on every pass); refit without them,
        # starting from the all-row solution (a global search on the calm rows alone can fall into
        # a wrong minimum where they excite little), if enough of them remain
        calm = np.flatnonzero(np.abs(dirs).max(axis=1) <= max_rest_weight)
        if len(calm) >= max(MIN_ROWS, MIN_KEPT_FRACTION * len(idx)) and len(calm) < len(idx):
            m0 = res.model
            u_calm = used.rows(calm)

            try:
                r_calm = identify_robust(u_calm.session(source), enc, loss="l2", estimator=estimator, side=side,
                                         directions=dirs[calm],
                                         starts_deg=((m0.theta_z_deg, m0.theta_y_deg, m0.phi_z_deg, m0.phi_y_deg),))
            except SolverFailure:           # the calm rows alone do not converge: keep the all-row fit
                r_calm = None
            if r_calm is not None:
                # kept only if the calm rows determine the axes about as well as all rows do (on a
                # sweep where few rows are calm they do not, and the refit wanders off); compared
                # sandwich with sandwich: the independent-rows sd shrinks as 1/sqrt(rows) however
                # strongly the rows are correlated, so it would always favour all rows
                all_sd = _axis_sd(*(sandwich or robust_cov(used, res, dirs)))
                calm_cov = robust_cov(u_calm, r_calm, dirs[calm])
                calm_sd = _axis_sd(*calm_cov)
                if all(calm_sd[a] <= CALM_SD_RATIO * all_sd[a] for a in ("ttj", "stj")):
                    excluded = len(idx) - len(calm)
                    idx, used, dirs, res = idx[calm], u_calm, dirs[calm], r_calm
                    sandwich = calm_cov if sandwich is not None else None
    gn_sd = dict(res.sd_deg)
    resting = 0 if dirs is None or max_rest_weight is None else int(
        (np.abs(dirs).max(axis=1) > max_rest_weight).sum())
    if sandwich is not None:
        cov, ang = sandwich
        _set_uncertainty(res, cov[:4, :4], ang)
    fit = res.model.extra["fit"]
    delta = np.array(fit["play_deg"]) if dirs is not None else None
    acq = {"mode": CONTINUOUS, "lag_s": round(est["lag_s"], 6), "lag_estimated": lag_s is None,
           "rows_used": len(used.t_s), "rows_recorded": len(tm.t_s), "rest_rows_excluded": int(excluded),
           "resting_rows_kept": resting,
           "row_spacing_s": round(float(np.median(np.diff(used.t_s))), 6) if len(used.t_s) > 1 else None,
           "rest_offset_counts": None if delta is None else (delta / enc.gimbal_step_deg).round(4).tolist(),
           "uncertainty": (f"sandwich two-way clustered: Newey-West (Bartlett window {CORRELATION_WINDOW_S:g} s of "
                           "rows) and rows with the same gimbal counts"
                           + ("; marginalised over the estimated lag)" if lag_s is None and lag_in_covariance
                              else ")")
                           if uncertainty == "sandwich" else "independent rows (Gauss-Newton x chi2/dof)"),
           "independent_rows_sd_deg": {k: round(v, 6) for k, v in gn_sd.items()},
           "note": "platform yaw phi read lag_s after the gimbals (positive: late), interpolated to the gimbal "
                   "timestamps; rows_used rows spread evenly in time identified, a gimbal resting at the edge of "
                   "its count read off by s*rest_offset (s = +-1 its entry side, weighted by how long it held the "
                   "count); uncertainty from the per-row influence of the residuals, allowing for unequal and "
                   "serially correlated row errors"}
    if lag_s is None:
        acq.update(lag_sd_s=None if not math.isfinite(est["lag_sd_s"]) else round(est["lag_sd_s"], 6),
                   lag_evaluations=est["evaluations"], lag_search_rows=est["rows_used"])
    if uncertainty == "sandwich" and resting > RESTING_CAUTION_SHARE * len(used.t_s):
        acq["caution"] = (f"{resting} of the {len(used.t_s)} rows used have a gimbal waiting in its count (too few "
                          "others to leave them out): the rest model does not cover such rows, so the sd may be "
                          "too small, TTJ most. Prefer the sequential design's second stage, or stop-and-go, for "
                          "a calibrated sd")
    fit["acquisition"] = acq
    return {"lag": est, "identification": res, "rows": len(used.t_s)}


def telemetry_from_session(session: Session) -> Telemetry:
    """The rows of a continuous session, checked: ``t_s`` present and strictly increasing, at least
    :data:`MIN_ROWS` rows, no heel positions (orientation only). :class:`BadInput` names the row."""
    src = session.source
    if session.t_s is None:
        raise BadInput("a continuous session (# acquisition: continuous) needs a t_s column (the telemetry time "
                       "of each row)", file=src, where="header")
    if session.n < MIN_ROWS:
        raise BadInput(f"a continuous session needs at least {MIN_ROWS} rows to estimate the platform lag, "
                       f"found {session.n}", file=src)
    if session.has_positions:
        raise BadInput("a continuous session is identified from orientation only; drop the px_mm, py_mm, pz_mm "
                       "columns", file=src, where="header")
    t = np.asarray(session.t_s, float)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        line = session.line_numbers[k] if session.line_numbers is not None else None
        raise BadInput(f"t_s = {t[k]:g} s does not increase (previous row {t[k - 1]:g} s): the rows of a "
                       f"continuous session must be in time order", file=src,
                       where=f"line {line}, column t_s" if line is not None else f"row {k + 1}, column t_s")
    return Telemetry(t, np.asarray(session.psi_deg, float), np.asarray(session.theta_deg, float),
                     np.asarray(session.phi_deg, float))


@casadi_serial
def identify_session(session: Session, encoders=None, **kw):
    """:func:`identify_continuous` on a continuous session read from CSV (checked first); returns
    the :class:`~identification.fit.Identification` with ``fit.acquisition`` filled in."""
    tm = telemetry_from_session(session)
    check_excitation(session, encoders or EncoderModel.paper())
    return identify_continuous(tm, encoders, source=session.source, **kw)["identification"]
