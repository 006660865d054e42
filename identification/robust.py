"""Robust and backlash-aware estimation of the axes: one CasADi/Ipopt NLP over all samples.

:func:`identify_robust` fits the same model as :func:`identification.fit.identify` (shared axis
angles, per-sample α_i, β_i) with two optional extensions:

``loss``  a robust loss on each sample's whitened residual norm ``s_i = |r_i|`` (r from
          :func:`identification.residuals.rotation_residual`, ``ml`` or ``paper`` weighting):

          * ``l2``      ``½ s²`` (plain least squares / maximum likelihood)
          * ``huber``   pseudo-Huber ``c²(√(1 + s²/c²) − 1)``: quadratic near 0, linear beyond c
          * ``cauchy``  ``½ c² log(1 + s²/c²)``: bounded influence, a gross outlier is ignored

          with scale c (default 3: a 3-D whitened residual is ≈ √3 for a good sample). Each start
          is first solved with pseudo-Huber (nearly convex in the residual), then with the chosen
          loss, so Cauchy does not lock onto a bad basin.
``play``  per-gimbal backlash offsets ``b_ψ, b_θ`` (deg) as extra unknowns: the foot lags the
          gimbal ring by ``b`` against the last direction of motion, so the reading that explains
          sample i is ``ψ_i − b_ψ·d_ψ,i`` (``d`` = ±1, the approach direction, from the session
          order). The readings' σ then excludes the play term (it is modelled, not noise).

Uncertainty: Gauss-Newton information of the IRLS-weighted residuals (weight ``ρ'(s)/s`` per
sample, so down-weighted outliers do not count), scaled by the weighted residual variance; the
axis block is mapped to the cone as in :mod:`identification.information`.
The paper's plain least-squares objective stays the default of :func:`identification.fit.identify`;
this module is selected with ``ankle-ocp identify --loss huber|cauchy`` or ``--play``.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from functools import lru_cache

import casadi as ca
import numpy as np
from casadi.tools import entry, struct_symMX

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp import kinematics as kin
from ankle_ocp.chain import initial_joint_angles
from ankle_ocp.encoders import EDGE_SPREAD_START_COUNTS, EncoderModel
from ankle_ocp.errors import BadInput, SolverFailure
from ankle_ocp.formats.session import Session
from ankle_ocp.model import PatientModel
from identification import information as info
from identification.layout import layout
from identification.fit import (SEARCH_SUBSET, Identification, anatomical_deg, canonical_angles, check_excitation,
                                rig_frame_angles, search_starts, spread_subset)
from identification.residuals import rotation_residual
from identification.row_blocks import eliminate_own, row_blocks, shared_information

LOSSES = ("l2", "huber", "cauchy")
DEFAULT_SCALE = 3.0
_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def rho(loss: str, s2, c: float):
    """Loss of a squared whitened residual norm ``s2`` (numpy or CasADi)."""
    m = kin.ops(s2)
    if loss == "l2":
        return 0.5 * s2
    if loss == "huber":
        return c * c * (m.sqrt(1 + s2 / (c * c)) - 1)
    if loss == "cauchy":
        log = ca.log if m is kin._CasadiOps else np.log
        return 0.5 * c * c * log(1 + s2 / (c * c))
    raise ValueError(loss)


def irls_weight(loss: str, s2: np.ndarray, c: float) -> np.ndarray:
    """``2 ρ'(s²)``: the weight of each sample's residual in the Gauss-Newton information."""
    s2 = np.asarray(s2, float)
    if loss == "l2":
        return np.ones_like(s2)
    if loss == "huber":
        return 1.0 / np.sqrt(1 + s2 / c ** 2)
    return 1.0 / (1 + s2 / c ** 2)


def decision_entries(n: int, play: bool) -> list:
    """The robust fit's unknowns: ``axes`` (4), ``q`` (2 × n: α_i, β_i), with ``play`` the two
    per-gimbal offsets ``play``."""
    return [entry("axes", shape=4), entry("q", shape=(2, n))] + ([entry("play", shape=2)] if play else [])


def parameter_entries(n: int) -> list:
    """Its parameters: ``meas`` (3 × n, rad), ``sigma`` (3), ``dirs`` (2 × n: each gimbal's offset multiplier)."""
    return [entry("meas", shape=(3, n)), entry("sigma", shape=3), entry("dirs", shape=(2, n))]


def pack(n: int, meas_rad: np.ndarray, sigma_rad: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """The parameter vector of :func:`parameter_entries` ((n, k) arrays row by row)."""
    lay = layout(parameter_entries, n)
    p = np.empty(lay.size)
    for name, value in (("meas", meas_rad), ("sigma", sigma_rad), ("dirs", dirs)):
        p[lay[name]] = np.ravel(value)
    return p


@lru_cache(maxsize=16)
def _solver(n: int, estimator: str, loss: str, c: float, play: bool):
    X, P = struct_symMX(decision_entries(n, play)), struct_symMX(parameter_entries(n))
    x, p = X.cat, P.cat
    meas, sig, dirs = P["meas"], P["sigma"], P["dirs"]
    ax, q = X["axes"], X["q"]
    if play:
        b = X["play"]
        meas = meas - ca.vertcat(dirs[0, :] * b[0], dirs[1, :] * b[1], ca.MX.zeros(1, n))
    s_ax, s_q, s_m, s_sig = ca.SX.sym("a", 4), ca.SX.sym("q", 2), ca.SX.sym("m", 3), ca.SX.sym("s", 3)
    r = rotation_residual(estimator)(s_ax, s_q, s_m, s_sig)
    term = ca.Function("term", [s_ax, s_q, s_m, s_sig], [rho(loss, ca.sumsqr(r), c)])
    f = ca.sum2(term.map(n, "serial")(ax, q, meas, sig))
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": 1e-10,
            "ipopt.acceptable_tol": 1e-7, "ipopt.max_iter": 500}
    return ca.nlpsol(f"robust_{n}_{estimator}_{loss}_{int(play)}", "ipopt", {"x": x, "p": p, "f": f}, opts)


def approach_directions(session: Session, min_step_deg: float = 0.1) -> np.ndarray:
    """(n, 2) last direction of motion (±1, 0 before the first move) of each gimbal, from the order."""
    out = np.zeros((session.n, 2))
    for k, x in enumerate((session.psi_deg, session.theta_deg)):
        last, prev = 0.0, 0.0
        for i, xi in enumerate(np.asarray(x, float)):
            if abs(xi - prev) > min_step_deg:
                last = math.copysign(1.0, xi - prev)
            out[i, k] = last
            prev = xi
    return out


@casadi_serial
def identify_robust(session: Session, encoders: EncoderModel | None = None, *, estimator: str = "ml",
                    loss: str = "huber", scale: float = DEFAULT_SCALE, play: bool = False, side: str = "right",
                    outlier_threshold: float | None = None, starts_deg=None, directions=None):
    """Identify the axes with a robust loss and/or backlash offsets; returns an
    :class:`identification.fit.Identification` whose ``model.extra['fit']`` records
    ``estimator``, ``loss``, ``loss_scale``, ``play_deg`` and ``outliers``.

    ``directions`` ((n, 2), implies ``play``): the known multiplier of each gimbal's offset per
    sample instead of the approach direction from the order (e.g. ±1 for a gimbal resting at the
    edge of its count it entered by, 0 while it moves: :mod:`identification.continuous`); the
    readings keep their full σ."""

    if estimator not in ("ml", "paper"):
        raise BadInput(f"unknown estimator {estimator!r}; expected ml or paper", where="--estimator")
    if loss not in LOSSES:
        raise BadInput(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}", where="--loss")
    if not (math.isfinite(scale) and scale > 0):
        raise BadInput(f"expected a positive loss scale, got {scale:g}", where="--loss-scale")
    if session.heel_mm is not None:
        session = Session(session.psi_deg, session.theta_deg, session.phi_deg, None, session.t_s, session.source,
                          session.comments)  # orientation only (positions: use identification.fit)
    enc = encoders or EncoderModel.for_session(session.comments)
    check_excitation(session, enc)
    meas_deg = np.column_stack([session.psi_deg, session.theta_deg, session.phi_deg])
    n = session.n
    edge = enc.rest == "edge-outward"
    if edge:
        # servo rest of an outward-approach session: reading − true = s·δ per gimbal with s the known
        # entry side. δ is not assumed (it is the rig's own coast): the play parameters estimate it,
        # and the gimbals are weighted by the conservative spread (uniform over half a count)
        play = True
        enc_w = replace(enc, edge_coast_sd_counts=EDGE_SPREAD_START_COUNTS)
        dirs = enc.rest_signs(meas_deg)
    elif directions is not None:
        play, enc_w = True, enc
        dirs = np.asarray(directions, float).reshape(n, 2)
    else:
        enc_w = replace(enc, backlash_deg=0.0) if play else enc
        dirs = approach_directions(session) if play else np.zeros((n, 2))
    sig = np.radians(enc_w.sigma_deg())
    p = pack(n, np.radians(meas_deg), sig, dirs)
    lay = layout(decision_entries, n, play)
    axes, qs = lay["axes"], lay["q"]
    lbx, ubx = np.full(lay.size, -np.inf), np.full(lay.size, np.inf)
    lbx[axes][[0, 2]], ubx[axes][[0, 2]] = -np.pi / 2, np.pi / 2     # the elevations θz, φz
    lbx[qs], ubx[qs] = -np.pi / 2, np.pi / 2
    if play:
        lbx[lay["play"]], ubx[lay["play"]] = -math.radians(5), math.radians(5)
    stages = ["huber", loss] if loss != "huber" else ["huber"]
    if loss == "l2":
        stages = ["l2"]
    best, tried, total = None, [], 0.0
    if starts_deg is not None:
        groups = [[("given", rig_frame_angles(st, side)) for st in starts_deg]]
    else:  # identification.fit's: the closed-form estimate and the nominal axes, the fixed set if neither converges
        rows = spread_subset(n, SEARCH_SUBSET) if n > SEARCH_SUBSET else np.arange(n)
        groups = [search_starts(meas_deg[rows], side), search_starts(meas_deg[rows], side, fallback=True)]
    for group in groups:
        if best is not None:
            break
        for kind, ax0 in group:
            x = np.zeros(lay.size)
            x[axes], x[qs] = ax0, initial_joint_angles(ax0, meas_deg).reshape(-1)
            status, f = "", math.inf
            for stage in stages:
                solver = _solver(n, estimator, stage, float(scale), play)
                t0 = time.perf_counter()
                try:
                    sol = solver(x0=x, p=p, lbx=lbx, ubx=ubx)
                except RuntimeError as exc:
                    status = f"error: {exc}"
                    break
                total += time.perf_counter() - t0
                status = solver.stats()["return_status"]
                x, f = np.asarray(sol["x"]).ravel(), float(sol["f"])
            tried.append({"kind": kind, "start_deg": anatomical_deg(ax0, side), "status": status, "objective": f})
            if status in _OK and (best is None or f < best[1] - 1e-9):
                best = (x, f, status)
    if best is None:
        raise SolverFailure(f"{session.source}: Ipopt did not converge from any of {len(tried)} starts "
                            f"({'; '.join(t['status'] for t in tried)})")
    x, f, status = best
    # --- uncertainty: IRLS-weighted Gauss-Newton, each row's α_i, β_i eliminated (O(n)) ----------
    b_sol = x[lay["play"]] if play else None
    q_sol = x[qs].reshape(n, 2)
    r, Js, Jq = row_blocks(x[axes], q_sol, np.radians(meas_deg), sig, estimator, dirs if play else None, b_sol)
    s2 = np.sum(r ** 2, axis=1)
    w = irls_weight(loss, s2, scale)
    thr = outlier_threshold if outlier_threshold is not None else max(3.0 * scale, 5.0)
    outliers = np.flatnonzero(np.sqrt(s2) > thr)
    Jt = eliminate_own(Js, Jq)
    S_inv = np.linalg.pinv(shared_information(Jt, w))
    n_eff = float(np.sum(w > 0.5))
    dof = max(3 * n_eff - (4 + 2 * n_eff + (2 if play else 0)), 1.0)
    chi2w = float(np.sum(w * s2 * (w > 0.5)))
    if estimator == "ml":
        scale2 = chi2w / dof
        cov = scale2 * S_inv
    else:  # sandwich with the encoder-implied residual covariance (as identification.information)
        Om = np.array(info.residual_covariance_blocks(np.radians(meas_deg), sig, "paper"))     # (n, 3, 3)
        mid = np.einsum("n,nip,nij,njq->pq", w ** 2, Jt, Om, Jt)
        cov = S_inv @ mid @ S_inv
        scale2 = 1.0
    cov_axes = cov[:4, :4]
    ut = info.axis_uncertainty((x[0], x[1]), cov_axes[:2, :2])
    us = info.axis_uncertainty((x[2], x[3]), cov_axes[2:, 2:])
    # --- canonical axes --------------------------------------------------------------------
    q = q_sol
    T_rig, S_rig = kin.axis_from_angles(x[0], x[1]), kin.axis_from_angles(x[2], x[3])
    (tz, ty, pz, py), alpha_deg, beta_deg = canonical_angles(x[:4], q, side)
    meas_eff = np.radians(meas_deg).copy()
    play_deg = [0.0, 0.0]
    if play:
        play_deg = np.degrees(b_sol).tolist()
        meas_eff[:, :2] -= dirs * b_sol
    rot_res = np.array([math.degrees(np.linalg.norm(kin.rotation_error(kin.platform_rotation(*meas_eff[i]),
                                                                         kin.foot_rotation(T_rig, S_rig, *q[i]))))
                        for i in range(n)])
    fit = {"n_samples": n, "estimator": estimator, "loss": loss, "loss_scale": scale if loss != "l2" else None,
           "play_estimated": play, "play_deg": play_deg if play else None,
           "outliers": outliers.tolist(), "outlier_threshold_sigma": thr,
           "rms_residual": float(np.sqrt(np.mean(rot_res ** 2))),
           "rms_residual_unit": "deg (orientation misfit per sample)", "solver_status": status,
           "solve_time_s": total, "objective": f, "chi2": chi2w, "dof": dof, "residual_variance_ratio": scale2,
           "weights": {"sigma_deg": enc_w.sigma_deg().round(6).tolist(), "heel_sigma_mm": None,
                       "note": "residuals divided by each measurement's resolution; robust loss on the whitened norm"},
           "starts": tried}
    extra = {"samples": [{"alpha_deg": round(float(a), 6), "beta_deg": round(float(b), 6), "residual_deg": round(float(e), 6),
                          "weight": round(float(wi), 6)} for a, b, e, wi in zip(alpha_deg, beta_deg, rot_res, w)],
             "fit": fit, "ttj_extra": {"sd_deg": ut.sd_deg}, "stj_extra": {"sd_deg": us.sd_deg},
             "covariance_axes_deg2": np.degrees(np.degrees(cov_axes)).round(9).tolist()}
    model = PatientModel(tz, ty, pz, py, side=side, ttj_ci95_deg=ut.ci95_deg, stj_ci95_deg=us.ci95_deg, extra=extra)
    return Identification(model, {"ttj": ut.sd_deg, "stj": us.sd_deg}, {"ttj": ut.ci95_deg, "stj": us.ci95_deg},
                          fit["rms_residual"], None, n, estimator, status, total, f, alpha_deg, beta_deg, rot_res,
                          None, cov_axes, tried, None)
