"""Identify the axes from stop-and-go sessions and continuous records (therapy run logs, sweeps) together.

Every therapy run moves the foot about the patient's axes for minutes while the encoders are read
at 100 Hz: its log is a continuous session, and identified with the patient's sessions it refines
the model. :func:`identify_combined` fits one model to all of them:

* **rows**: each stop-and-go sample as :func:`identification.fit.identify` treats it (its
  acquisition's rest offsets δ, entry sides ±1, the spread identify estimated, identify's prior on
  δ); each continuous record thinned to its *distinct readings* (:func:`distinct_rows`): at 100 Hz
  a slow or resting foot is read in the same three encoder counts row after row and pass after
  pass, and a reading repeated is the same equation again (its own α, β take the same value), not
  new information. Those rows get the sweep's rest model (a gimbal waiting in its count reads
  s·w·δ off, :func:`identification.continuous.rest_directions`, a δ pair per record under the coast
  prior), each wait its own offset about it (:func:`rest_episodes`: the waits' rests differ by a
  tenth of a count, and one δ for all lets the difference alias into the axes), uniform
  quantisation sd, and a platform lag τ per record (φ read at t + τ);
* **fit**: the start is the stop-and-go fit (else a search on a spread subset of the rows), then a
  Levenberg-Marquardt over every row with each row's α, β eliminated (block-arrow, O(n)), shared
  unknowns the axes, every record's δ and τ and every wait's offset (a sparse LU of the normal
  equations);
* **uncertainty**: a sandwich of the rows' scores with their residuals (:func:`_covariance`): a
  continuous record's rows correlated within a second, a revisited stop-and-go pose's samples
  summed; the model's own (every row independent) is recorded beside it.

With stop-and-go sessions among the records, the result carries the verdict of
:func:`identification.refinement.refinement` against their fit alone (the model the run refines).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp.chain import ChainModel, decompose_orientations
from ankle_ocp.encoders import EDGE_SPREAD_START_COUNTS, EncoderModel
from ankle_ocp.errors import BadInput, Degenerate, SolverFailure
from ankle_ocp.formats.session import CONTINUOUS, Session, combine_sessions
from ankle_ocp.model import PatientModel
from identification import information as info
from identification.continuous import rest_directions, spread_rows, telemetry_from_session
from identification.fit import (MAX_AXIS_SD_DEG, Identification, canonical_angles, check_excitation, identify,
                                rig_frame_angles)
from identification.information import repeat_groups
from identification.refinement import refinement
from identification.residuals import rotation_residual

#: Levenberg-Marquardt: converged when no shared unknown moves by more than this many of its sd
STEP_TOL_SD = 1e-4
#: ... or, when no step descends any more (the objective's rounding), when a Gauss-Newton step would move
#: none by more than this: 1 % of its sd, nothing the estimate's uncertainty could tell apart
STUCK_TOL_SD = 1e-2
MAX_ITER = 60
#: the search for a start on continuous records alone runs on this many spread rows
SEARCH_ROWS = 300
#: lags (s) a record's platform may read late (positive) or early; beyond them the fit is refused
LAG_LIMIT_S = 0.2
#: the reported covariance (a sandwich): rows of a continuous record this close in time (s) correlated
SANDWICH_WINDOW_S = 1.0
#: sd (gimbal counts) of where a gimbal that waited in its count rests, about the rest model's s·w·δ
EPISODE_SD_COUNTS = EDGE_SPREAD_START_COUNTS


def distinct_rows(psi_deg, theta_deg, phi_deg, directions: np.ndarray, encoders: EncoderModel) -> np.ndarray:
    """Indices (time order) of the first row of each distinct reading: the three encoder counts and
    the rest class of each gimbal (waiting in its count, entered from which side, or moving)."""
    g, p = encoders.gimbal_step_deg or 1e-3, encoders.platform_step_deg or 1e-3
    d = np.asarray(directions, float)
    key = np.column_stack([np.round(np.asarray(psi_deg) / g), np.round(np.asarray(theta_deg) / g),
                           np.round(np.asarray(phi_deg) / p), np.sign(d) * (np.abs(d) > 0.5), np.abs(d) > 0])
    return np.sort(np.unique(key, axis=0, return_index=True)[1])


@lru_cache(maxsize=2)
def _row_function(estimator: str) -> ca.Function:
    """One row: (axes 4, q 2, meas 3, σ 3) → r, ∂r/∂axes, ∂r/∂q, ∂r/∂meas."""
    ax, q, m, sg = ca.SX.sym("a", 4), ca.SX.sym("q", 2), ca.SX.sym("m", 3), ca.SX.sym("s", 3)
    r = rotation_residual(estimator)(ax, q, m, sg)
    return ca.Function(f"combined_row_{estimator}", [ax, q, m, sg],
                       [r, ca.densify(ca.jacobian(r, ax)), ca.densify(ca.jacobian(r, q)), ca.densify(ca.jacobian(r, m))])


@lru_cache(maxsize=2)
def _residual_function(estimator: str) -> ca.Function:
    return rotation_residual(estimator)


@dataclass
class _Record:
    """One acquisition's rows as the joint fit sees them."""

    name: str
    continuous: bool
    meas_deg: np.ndarray            # (n, 3) readings (φ at the row's own time)
    sigma_rad: np.ndarray           # (n, 3) each row's reading sd
    directions: np.ndarray          # (n, 2) multiplier of the record's (δ_ψ, δ_θ) per row
    delta0_rad: np.ndarray          # (2,) start of δ
    prior_sd_rad: np.ndarray | None  # (2,) Gaussian prior on δ
    prior_mean_rad: np.ndarray | None
    t_s: np.ndarray | None = None   # continuous: row times, and the whole record for φ(t + τ)
    t_all: np.ndarray | None = None
    phi_all: np.ndarray | None = None
    revisit: np.ndarray | None = None  # stop-and-go: pose label (revisits share their errors)
    #: continuous: (n, 2) the rest episode of each gimbal a row belongs to (-1: moving through its count),
    #: and each episode's prior sd (rad) of its own offset
    episode: np.ndarray | None = None
    episode_sd_rad: np.ndarray | None = None
    recorded: int = 0

    def phi_at(self, lag_s: float) -> np.ndarray:
        if not self.continuous:
            return self.meas_deg[:, 2]
        return np.interp(self.t_s + lag_s, self.t_all, self.phi_all)

    def phi_rate(self, lag_s: float, half_window_s: float = 0.05) -> np.ndarray:
        """dφ/dt (deg/s) at t + τ, a central difference over ±50 ms (one 100 Hz row is mostly a count step)."""
        t = self.t_s + lag_s
        return (np.interp(t + half_window_s, self.t_all, self.phi_all)
                - np.interp(t - half_window_s, self.t_all, self.phi_all)) / (2 * half_window_s)


def _stop_and_go_records(sessions: list[Session], names: list[str], start: Identification, enc0: EncoderModel
                         ) -> list[_Record]:
    """The stop-and-go sessions as identify fitted them: its rest offsets, spread and prior."""
    rest = start.model.extra["fit"]["weights"]["rest"]
    sig = np.radians(np.asarray(start.model.extra["fit"]["weights"]["sigma_deg"], float))
    out = []
    offs = rest.get("offset_counts")
    offs = ([offs] if len(sessions) == 1 else offs) if offs is not None else [[0.0, 0.0]] * len(sessions)
    for k, (s, name) in enumerate(zip(sessions, names)):
        enc = EncoderModel.for_session(s.comments, noise_deg=enc0.noise_deg)
        meas = np.column_stack([s.psi_deg, s.theta_deg, s.phi_deg])
        step = math.radians(enc.gimbal_step_deg)
        edge = rest.get("estimated", False)
        out.append(_Record(
            name, False, meas, np.tile(sig, (s.n, 1)), enc.rest_signs(meas) if edge else np.zeros((s.n, 2)),
            np.asarray(offs[k], float) * step if edge else np.zeros(2),
            np.asarray(enc.coast_prior_sd_counts, float) * step if edge else None,
            (0.5 - np.asarray(enc.coast_prior_counts, float)) * step if edge else None,
            revisit=repeat_groups(meas), recorded=s.n))
    return out


def rest_episodes(counts: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(n,) episode label of each row of one gimbal: rows of one run of a count that the gimbal
    waited in (rest weight > 0) share a label, every other row is -1."""
    run = np.r_[0, np.cumsum(np.diff(counts) != 0)]
    return np.where(np.asarray(weights) > 0, run, -1)


def _continuous_record(session: Session, name: str, enc0: EncoderModel, all_rows: bool,
                       episode_sd_counts: float) -> _Record:
    """A continuous record's distinct readings, each gimbal's rest episodes, the rest model and prior."""
    tm = telemetry_from_session(session)
    enc = EncoderModel.paper(noise_deg=enc0.noise_deg)
    step_deg = enc.gimbal_step_deg
    dirs = rest_directions(tm, step_deg)
    idx = np.arange(len(tm.t_s)) if all_rows else distinct_rows(tm.psi_deg, tm.theta_deg, tm.phi_deg, dirs, enc)
    meas = np.column_stack([tm.psi_deg, tm.theta_deg, tm.phi_deg])[idx]
    w = np.abs(dirs[idx])
    # a gimbal waiting in its count reads one error for the whole wait: the wait's own offset (shared by
    # its rows, about the rest model's s·w·δ), on top of the readings' quantisation sd
    sig_u = np.radians(enc.sigma_deg())
    sigma = np.tile(sig_u, (len(idx), 1))
    ep = np.column_stack([rest_episodes(np.round(np.asarray(x, float) / step_deg), np.abs(dirs[:, g]))[idx]
                          for g, x in enumerate((tm.psi_deg, tm.theta_deg))])
    episode = np.full_like(ep, -1)
    # one label per (gimbal, run): runs of ψ and θ numbered apart
    key = np.where(ep >= 0, ep * 2 + np.arange(2)[None, :], -1)
    uniq, inv = np.unique(key[key >= 0], return_inverse=True)
    episode[key >= 0] = inv
    # the episode's offset about its rest-model mean: sd growing with how long the gimbal waited
    w_ep = np.zeros(len(uniq))
    np.maximum.at(w_ep, inv, w[key >= 0])
    # δ under the coast prior of a stop-and-go session: the data pin δ_ψ only weakly, and without it the fit can
    # put it beyond the half count a reading can be off by, trading it against the STJ axis
    step = math.radians(step_deg)
    mean = (0.5 - np.asarray(enc.coast_prior_counts, float)) * step
    return _Record(name, True, meas, sigma, dirs[idx], mean, np.asarray(enc.coast_prior_sd_counts, float) * step, mean,
                   t_s=np.asarray(tm.t_s, float)[idx], t_all=np.asarray(tm.t_s, float),
                   phi_all=np.asarray(tm.phi_deg, float), episode=episode,
                   episode_sd_rad=np.maximum(w_ep, 1e-3) * episode_sd_counts * step, recorded=len(tm.t_s))


#: local columns of one row: axes (4), its record's δ (2), its record's lag, its ψ and θ rest episodes
_LOCAL = 9


class _Joint:
    """The joint least-squares problem over every record's rows. Shared unknowns s = [axes (4), δ
    (2 per record), τ (1 per continuous record with a lag), one offset per rest episode]; own
    q_i = (α_i, β_i). Each row touches at most :data:`_LOCAL` shared unknowns, so its Jacobian is
    kept as a local block with the column index of each entry (``cols``; ``p`` = none)."""

    def __init__(self, records: list[_Record], estimator: str, lag: bool):
        self.records, self.estimator = records, estimator
        self.n = sum(len(r.meas_deg) for r in records)
        self.rec = np.concatenate([np.full(len(r.meas_deg), k) for k, r in enumerate(records)])
        self.cont = [k for k, r in enumerate(records) if r.continuous and lag]
        self.n_glob = 4 + 2 * len(records) + len(self.cont)
        ep_base, cols, prior = self.n_glob, [], []
        for k, r in enumerate(records):
            m = len(r.meas_deg)
            c = np.full((m, _LOCAL), -1, dtype=np.int64)
            c[:, :4] = np.arange(4)
            c[:, 4:6] = 4 + 2 * k + np.arange(2)
            if k in self.cont:
                c[:, 6] = 4 + 2 * len(records) + self.cont.index(k)
            if r.prior_sd_rad is not None:
                prior += [(4 + 2 * k + g, r.prior_mean_rad[g], r.prior_sd_rad[g]) for g in (0, 1)]
            if r.episode is not None and len(r.episode_sd_rad):
                c[:, 7:9] = np.where(r.episode >= 0, ep_base + r.episode, -1)
                prior += [(ep_base + e, 0.0, sd) for e, sd in enumerate(r.episode_sd_rad)]
                ep_base += len(r.episode_sd_rad)
            cols.append(c)
        self.p = ep_base
        self.cols = np.vstack(cols)
        self.cols[self.cols < 0] = self.p                      # a dummy column, dropped
        pr = np.array(prior, float).reshape(-1, 3)
        self.prior_idx, self.prior_mean, self.prior_sd = pr[:, 0].astype(np.int64), pr[:, 1], pr[:, 2]
        self.dirs = np.vstack([r.directions for r in records])
        self.sigma = np.vstack([r.sigma_rad for r in records])
        self.psi_theta = np.radians(np.vstack([r.meas_deg[:, :2] for r in records]))

    def delta(self, s: np.ndarray) -> np.ndarray:
        return s[4:4 + 2 * len(self.records)].reshape(-1, 2)

    def lags(self, s: np.ndarray) -> dict[int, float]:
        return {k: float(s[4 + 2 * len(self.records) + j]) for j, k in enumerate(self.cont)}

    def meas(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Corrected readings (n, 3, rad) at s, and dφ/dt (n, rad/s) of the lagged rows."""
        lags = self.lags(s)
        phi = np.concatenate([np.radians(r.phi_at(lags.get(k, 0.0))) for k, r in enumerate(self.records)])
        rate = np.concatenate([np.radians(r.phi_rate(lags[k])) if k in lags else np.zeros(len(r.meas_deg))
                               for k, r in enumerate(self.records)])
        ext = np.append(s, 0.0)                                # the dummy column's value
        off = self.dirs * self.delta(s)[self.rec] + ext[self.cols[:, 7:9]]
        return np.column_stack([self.psi_theta - off, phi]), rate

    def blocks(self, s: np.ndarray, q: np.ndarray):
        """r (n, 3), local ∂r/∂s (n, 3, _LOCAL) at the columns ``cols``, ∂r/∂q (n, 3, 2)."""
        m, rate = self.meas(s)
        f = _row_function(self.estimator).map(self.n, "serial")
        r, Ja, Jq, Jm = f(s[:4], q.T, m.T, self.sigma.T)
        r = np.asarray(r).T
        Ja = np.asarray(Ja).reshape(3, self.n, 4).transpose(1, 0, 2)
        Jq = np.asarray(Jq).reshape(3, self.n, 2).transpose(1, 0, 2)
        Jm = np.asarray(Jm).reshape(3, self.n, 3).transpose(1, 0, 2)
        Js = np.zeros((self.n, 3, _LOCAL))
        Js[:, :, :4] = Ja
        Js[:, :, 4:6] = -Jm[:, :, :2] * self.dirs[:, None, :]
        Js[:, :, 6] = Jm[:, :, 2] * rate[:, None]
        Js[:, :, 7:9] = -Jm[:, :, :2]
        Js[self.cols[:, None, :].repeat(3, axis=1) == self.p] = 0.0
        return r, Js, Jq

    def residuals(self, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        """r (n, 3) alone (the cost of a trial step)."""
        m, _ = self.meas(s)
        return np.asarray(_residual_function(self.estimator).map(self.n, "serial")(s[:4], q.T, m.T, self.sigma.T)).T

    def prior(self, s: np.ndarray) -> np.ndarray:
        """The priors' whitened residuals (on every record's δ and every rest episode's offset)."""
        return (s[self.prior_idx] - self.prior_mean) / self.prior_sd


def _inverse_2x2(M: np.ndarray) -> np.ndarray:
    a, b, c, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1]
    return np.stack([d, -b, -c, a], axis=1).reshape(-1, 2, 2) / (a * d - b * c)[:, None, None]


def _normal_equations(prob: _Joint, s, r, Js, Jq, lam: float = 0.0):
    """Shared-unknown normal equations with each row's q eliminated, priors included: (S (p, p),
    sparse CSC, g (p,), local C = H_sq H_qq⁻¹ (n, L, 2), H_qq⁻¹ (damped), g_q, H_sq)."""
    from scipy import sparse  # local import: scipy.sparse takes a while to load, only the joint fit needs it

    Hqq = np.einsum("nia,nib->nab", Jq, Jq)
    Dinv = _inverse_2x2(Hqq + lam * (Hqq * np.eye(2) + 1e-12 * np.eye(2)))
    Hsq = np.einsum("nip,nia->npa", Js, Jq)
    gq = np.einsum("nia,ni->na", Jq, r)
    C = Hsq @ Dinv
    S_loc = np.einsum("nip,niq->npq", Js, Js) - np.einsum("npa,nqa->npq", C, Hsq)
    g_loc = np.einsum("nip,ni->np", Js, r) - np.einsum("npa,na->np", C, gq)
    p = prob.p
    rows = np.broadcast_to(prob.cols[:, :, None], S_loc.shape).ravel()
    cols = np.broadcast_to(prob.cols[:, None, :], S_loc.shape).ravel()
    keep = (rows < p) & (cols < p)
    pi = prob.prior_idx
    S = sparse.coo_matrix((np.concatenate([S_loc.ravel()[keep], 1.0 / prob.prior_sd ** 2]),
                           (np.concatenate([rows[keep], pi]), np.concatenate([cols[keep], pi]))), shape=(p, p)).tocsc()
    g = np.bincount(prob.cols.ravel(), weights=g_loc.ravel(), minlength=p + 1)[:p]
    g[pi] += prob.prior(s) / prob.prior_sd
    return S, g, C, Dinv, gq, Hsq


def _factor(S):
    """A solver of S x = b (sparse LU; S is symmetric positive definite at a regular point)."""
    from scipy.sparse.linalg import splu  # local import: scipy.sparse takes a while to load, only the joint fit needs it

    return splu(S.tocsc())


def _global_sd(prob: _Joint, lu) -> np.ndarray:
    glob = np.arange(prob.n_glob)
    X = lu.solve(np.eye(prob.p)[:, glob])
    return X, np.sqrt(np.clip(np.diag(X[glob]), 1e-300, None))


def _solve(prob: _Joint, s: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, int, bool]:
    """Levenberg-Marquardt on the joint problem from (s, q): (s, q, objective, iterations, converged)."""
    from scipy import sparse  # local import: scipy.sparse takes a while to load, only the joint fit needs it

    def cost(s, q):
        r = prob.residuals(s, q)
        return r, 0.5 * float(np.sum(r * r) + np.sum(prob.prior(s) ** 2))

    r, f = cost(s, q)
    _, Js, Jq = prob.blocks(s, q)
    lam, it, converged = 1e-6, 0, False
    glob = np.arange(prob.n_glob)
    for it in range(1, MAX_ITER + 1):
        while True:
            S, g, C, Dinv, gq, Hsq = _normal_equations(prob, s, r, Js, Jq, lam)
            ds = -_factor(S + lam * sparse.diags(S.diagonal())).solve(g)
            ds_loc = np.append(ds, 0.0)[prob.cols]
            dq = -(Dinv @ (gq + np.einsum("npa,np->na", Hsq, ds_loc))[:, :, None])[:, :, 0]
            s_new, q_new = s + ds, q + dq
            ok = np.all(np.abs(q_new) < np.pi / 2) and all(abs(v) <= LAG_LIMIT_S for v in prob.lags(s_new).values())
            if ok:
                new = cost(s_new, q_new)
                if new[1] <= f:
                    break
            lam = max(lam * 10, 1e-6)
            if lam > 1e-3:      # steps stopped descending: at the optimum to rounding if a Gauss-Newton step is tiny
                S0, g0 = _normal_equations(prob, s, r, Js, Jq)[:2]
                lu = _factor(S0)
                sd = _global_sd(prob, lu)[1]
                if np.max(np.abs(lu.solve(g0)[glob]) / sd) < STUCK_TOL_SD:
                    return s, q, f, it, True
            if lam > 1e10:
                return s, q, f, it, False
        sd = _global_sd(prob, _factor(S))[1]
        s, q = s_new, q_new
        r, f = new
        _, Js, Jq = prob.blocks(s, q)
        lam = max(lam / 10, 1e-12)
        if np.max(np.abs(ds[glob]) / sd) < STEP_TOL_SD:
            converged = True
            break
    return s, q, f, it, converged


def _covariance(prob: _Joint, s: np.ndarray, q: np.ndarray) -> dict:
    """Covariance of the global shared unknowns (axes, δ, τ; q and the rest episodes eliminated).

    ``cov`` (reported): the sandwich S⁻¹(Σ u uᵀ)S⁻¹ of each row's score with its residual for its
    error, a stop-and-go pose's revisits summed (they re-read its errors), the rows of a continuous
    record correlated within :data:`SANDWICH_WINDOW_S` (Bartlett weights, Newey-West), the priors
    as they are. ``gauss_newton``: the model's own, every row independent with its reading sd
    (scaled up by χ²/dof above 1). Along a sweep the quantisation errors of successive readings are
    not independent (a path crossing count after count reads them in a pattern that averages out
    faster than independent draws would), and the model's covariance is too wide for it: over the
    accuracy benchmark's patients its cones held the truth for 100 % with a median error of a
    quarter of the cone; the sandwich sees that correlation in the residuals
    (docs/notes/accuracy.md)."""
    r, Js, Jq = prob.blocks(s, q)
    S, g, C, Dinv, gq, Hsq = _normal_equations(prob, s, r, Js, Jq)
    glob = np.arange(prob.n_glob)
    X, _ = _global_sd(prob, _factor(S))                                     # S⁻¹ restricted to the globals
    Xl = np.vstack([X, np.zeros((1, len(glob)))])[prob.cols]               # (n, L, k)
    G = Js.transpose(0, 2, 1) - C @ Jq.transpose(0, 2, 1)                  # (n, L, 3) score of each row
    U = np.einsum("nlk,nlm->nkm", Xl, G)                                    # (n, k, 3)
    label = np.empty(prob.n, dtype=np.int64)
    base = 0
    for k, rec in enumerate(prob.records):
        rows = np.flatnonzero(prob.rec == k)
        lab = rec.revisit if rec.revisit is not None else np.arange(len(rows))
        label[rows] = base + lab
        base += int(np.max(lab)) + 1
    Us = np.zeros((base, len(glob), 3))
    np.add.at(Us, label, U)
    Xp = X[prob.prior_idx] / prob.prior_sd[:, None]
    cov = np.einsum("gkm,gjm->kj", Us, Us) + Xp.T @ Xp
    pr = prob.prior(s)
    # the same with each row's residual for its error (a sandwich): rows of a continuous record
    # correlated within SANDWICH_WINDOW_S (Bartlett weights), a stop-and-go pose's revisits summed
    u = np.einsum("nkm,nm->nk", U, r)
    us = np.zeros((base, len(glob)))
    np.add.at(us, label, u)
    sand = us.T @ us + Xp.T @ Xp                         # the priors as they are (their residuals: one draw each)
    for k, rec in enumerate(prob.records):
        if not rec.continuous:
            continue
        rows = np.flatnonzero(prob.rec == k)
        t, uk = rec.t_s, u[rows]
        for lag in range(1, len(rows)):
            w = 1.0 - (t[lag:] - t[:-lag]) / SANDWICH_WINDOW_S
            if not np.any(w > 0):
                break
            c = (uk[lag:] * np.clip(w, 0, None)[:, None]).T @ uk[:-lag]
            sand += c + c.T
    chi2 = float(np.sum(r * r) + np.sum(pr * pr))
    dof = 3 * prob.n + len(pr) - (2 * prob.n + prob.p)
    ratio = chi2 / dof if dof > 0 else 1.0
    Sa = X[:4, :4]
    ev, V = np.linalg.eigh(0.5 * (sand + sand.T))
    sand = (V * np.clip(ev, 0.0, None)) @ V.T                # a time window on uneven rows need not be PSD
    return {"cov": sand, "gauss_newton": max(1.0, ratio) * cov, "chi2": chi2, "dof": dof, "ratio": ratio, "residual": r,
            "min_axis_information": float(np.linalg.eigvalsh(np.linalg.inv(Sa))[0]) if np.all(np.isfinite(Sa)) else 0.0}


@casadi_serial
def identify_combined(sessions: list[Session], names: list[str] | None = None, encoders: EncoderModel | None = None,
                      *, side: str = "right", estimator: str = "ml", lag: bool = True, all_rows: bool = False,
                      episode_sd_counts: float = EPISODE_SD_COUNTS) -> Identification:
    """One model from stop-and-go sessions and continuous records (run logs, sweeps) together (see
    the module docstring). ``lag``: estimate each continuous record's platform lag; ``all_rows``:
    fit every row of a continuous record instead of its distinct readings."""
    t0 = time.perf_counter()
    names = names or [s.source for s in sessions]
    enc0 = encoders or EncoderModel.paper()
    sg = [(s, n) for s, n in zip(sessions, names) if s.header.acquisition != CONTINUOUS]
    cont = [(s, n) for s, n in zip(sessions, names) if s.header.acquisition == CONTINUOUS]
    if not cont:
        raise BadInput("identify_combined needs a continuous record (a run log or acquire --continuous)", where="session")
    for s, n in sg:
        if s.has_positions:
            raise BadInput("has heel positions: a session combined with a run log is identified from orientation "
                           "only; drop the px_mm, py_mm, pz_mm columns or identify it on its own", file=n)
    records: list[_Record] = []
    start = None
    if sg:
        both = combine_sessions([s for s, _ in sg], [n for _, n in sg])
        start = identify(both, EncoderModel.for_session(both.comments, noise_deg=enc0.noise_deg), side=side,
                         estimator=estimator)
        records += _stop_and_go_records([s for s, _ in sg], [n for _, n in sg], start, enc0)
    for s, n in cont:
        check_excitation(s, EncoderModel.paper())
        records.append(_continuous_record(s, n, enc0, all_rows, episode_sd_counts))
    if start is None:                   # continuous records alone: identify's search on spread rows
        rec = records[0]
        sub = spread_rows(len(rec.meas_deg), SEARCH_ROWS)
        start = identify(Session(*rec.meas_deg[sub].T, source=rec.name), EncoderModel.paper(noise_deg=enc0.noise_deg),
                         side=side, estimator=estimator)
    ax0 = rig_frame_angles((start.model.theta_z_deg, start.model.theta_y_deg, start.model.phi_z_deg,
                            start.model.phi_y_deg), side)
    prob = _Joint(records, estimator, lag)
    s0 = np.zeros(prob.p)
    s0[:4] = ax0
    for k, rec in enumerate(records):
        s0[4 + 2 * k:6 + 2 * k] = rec.delta0_rad
    m0, _ = prob.meas(s0)
    q0, _ = decompose_orientations(ChainModel.from_angles(ax0), *np.degrees(m0).T)
    q0 = np.clip(q0, -1.5, 1.5)
    s, q, f, iters, converged = _solve(prob, s0, q0)
    if not converged:
        raise SolverFailure(f"{' + '.join(names)}: the joint fit did not converge in {iters} iterations")
    cv = _covariance(prob, s, q)
    cov = cv["cov"]
    ut = info.axis_uncertainty((s[0], s[1]), cov[:2, :2])
    us = info.axis_uncertainty((s[2], s[3]), cov[2:4, 2:4])
    if not (np.isfinite(ut.sd_deg) and np.isfinite(us.sd_deg)) or max(ut.sd_deg, us.sd_deg) > MAX_AXIS_SD_DEG \
            or cv["min_axis_information"] <= 0:
        raise Degenerate(f"{' + '.join(names)}: the rows together do not determine the axes (sd TTJ {ut.sd_deg:.3g}, "
                         f"STJ {us.sd_deg:.3g} deg)")
    res = _report(prob, s, q, f, cv, ut, us, side, estimator, names, iters, time.perf_counter() - t0, start)
    if sg:                              # the model the records refine: the stop-and-go sessions' fit alone
        res.refinement = refinement(start.model, res.model)        # its data include the sessions'
        res.model.extra["refinement"] = {**res.refinement.to_dict(), "previous": "the stop-and-go sessions alone"}
    return res


def _report(prob: _Joint, s, q, f, cv, ut, us, side, estimator, names, iters, seconds, start) -> Identification:
    (tz, ty, pz, py), alpha, beta = canonical_angles(s[:4], q, side)
    rot_res = np.degrees(np.linalg.norm(cv["residual"] * prob.sigma, axis=1))
    cov = cv["cov"]
    lags = prob.lags(s)
    step = EncoderModel.paper().gimbal_step_deg
    acquisitions = []
    for k, rec in enumerate(prob.records):
        a = {"source": rec.name, "mode": CONTINUOUS if rec.continuous else "stop-and-go",
             "rows_recorded": rec.recorded, "rows_used": len(rec.meas_deg),
             "rest_offset_counts": (np.degrees(prob.delta(s)[k]) / step).round(4).tolist()}
        if rec.continuous:
            j = 4 + 2 * len(prob.records) + prob.cont.index(k) if k in lags else None
            a.update(lag_s=round(lags.get(k, 0.0), 6), lag_estimated=k in lags,
                     lag_sd_s=round(math.sqrt(max(cov[j, j], 0.0)), 6) if j is not None else None,
                     rows="the distinct readings: each row whose three encoder counts and rest class were not read "
                          "before (a reading repeated is the same equation, not new information)")
        acquisitions.append(a)
    fit = {"n_samples": prob.n, "estimator": estimator, "loss": "l2", "method": "joint Levenberg-Marquardt over "
           "every record's rows, alpha and beta eliminated (identification.combined)",
           "rms_residual": float(np.sqrt(np.mean(rot_res ** 2))), "rms_residual_unit": "deg (orientation misfit per sample)",
           "solver_status": "converged (Levenberg-Marquardt)", "converged": True, "iterations": iters, "solve_time_s": seconds,
           "objective": f, "chi2": cv["chi2"], "dof": cv["dof"], "residual_variance_ratio": cv["ratio"],
           "sd_scale": round(math.sqrt(max(1.0, cv["ratio"])), 4), "acquisitions": acquisitions,
           "start": {"from": start.model.extra["fit"].get("method", "identification.fit.identify"),
                     "n_samples": start.n_samples},
           "gauss_newton_ci95_deg": {k: round(info.axis_uncertainty(ang, cv["gauss_newton"][sl, sl]).ci95_deg, 6)
                                     for k, ang, sl in (("ttj", (s[0], s[1]), slice(0, 2)),
                                                        ("stj", (s[2], s[3]), slice(2, 4)))},
           "uncertainty": f"sandwich of the rows' scores with their residuals (shared unknowns: axes, each record's rest "
                          f"offsets and lag; alpha, beta and the waits eliminated): a continuous record's rows correlated "
                          f"within {SANDWICH_WINDOW_S:g} s (Bartlett), a revisited stop-and-go pose's samples summed; "
                          f"gauss_newton_ci95_deg: the model's own, every row independent"}
    extra = {"samples": [{"alpha_deg": a, "beta_deg": b, "residual_deg": e} for a, b, e in
                         zip(*(np.round(v, 6).tolist() for v in (alpha, beta, rot_res)))],
             "fit": fit, "ttj_extra": {"sd_deg": ut.sd_deg}, "stj_extra": {"sd_deg": us.sd_deg},
             "covariance_axes_deg2": np.degrees(np.degrees(cov[:4, :4])).round(9).tolist()}
    model = PatientModel(tz, ty, pz, py, side=side, ttj_ci95_deg=ut.ci95_deg, stj_ci95_deg=us.ci95_deg, extra=extra)
    return Identification(model, {"ttj": ut.sd_deg, "stj": us.sd_deg}, {"ttj": ut.ci95_deg, "stj": us.ci95_deg},
                          fit["rms_residual"], None, prob.n, estimator, fit["solver_status"], seconds, f, alpha, beta,
                          rot_res, None, cov[:4, :4], [], None, True, None)
