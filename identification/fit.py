"""Identify the TTJ and STJ axes (and hinge points) from a session: the public entry point.

``identify(session)`` → :class:`Identification` (a :class:`~ankle_ocp.model.PatientModel` plus
fit statistics). Steps:

1. Check that the design can identify the axes at all (≥ 4 samples, both gimbals moved by more
   than the encoders resolve, a non-singular information matrix); otherwise
   :class:`~ankle_ocp.errors.Degenerate` (exit 3) says what excitation is missing.
2. Deterministic global search (the paper used MATLAB GlobalSearch): Ipopt from the closed-form
   estimate of both axes (:mod:`identification.axes_estimate`, which needs no start in the right
   basin) and from the nominal axes, each with per-sample α_i, β_i from the closed chain; the fixed
   anatomically spread starts only if neither converges; the lowest objective wins (of minima the rows
   cannot tell apart, within ``TIE_CHI2``, the one nearest the nominal axes). Large sessions
   are searched on a spread subset and the winner polished once on all rows
   (:mod:`identification.polish`). ``fit.converged`` / ``fit.status_note`` say whether the
   reported point is an optimum when Ipopt ended on another status.
3. Canonical representative of each axis (docs/formats.md#frames), mirrored back for a left foot.
4. Uncertainty from the Gauss-Newton information matrix and the residual variance
   (:mod:`identification.information`).

Sessions that say ``# servo_rest: edge-outward`` (``hil.acquire``'s default) also get the rest
offset of each gimbal inside its count estimated as two more shared unknowns, with the spread
around it from the residuals (:class:`_RestFit`; recorded in ``fit.weights.rest``), for either
estimator. Other sessions use the encoder model's fixed quantisation.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp import kinematics as kin
from ankle_ocp.chain import initial_joint_angles
from ankle_ocp.encoders import EDGE_SPREAD_FLOOR_COUNTS, EDGE_SPREAD_START_COUNTS, EncoderModel
from ankle_ocp.errors import BadInput, Degenerate, SolverFailure
from ankle_ocp.formats.session import Session
from ankle_ocp.model import STJ_NOMINAL_DEG, TTJ_NOMINAL_DEG, PatientModel, Positions, canonical_axis
from identification import information as info
from identification.axes_estimate import algebraic_axes, axis_rotations, platform_rotations, rotation_errors
from identification.polish import polish
from identification.nlp import NlpLayout, bounds, build_solver, pack_parameters, sample_data, shared_indices
from identification.refinement import Refinement
from identification.residuals import ESTIMATORS

#: anatomically spread starts (θz, θy, φz, φy) in degrees, right-foot frame; the first is nominal
STARTS_DEG = (
    (10.0, 80.0, 42.0, 20.0),
    (0.0, 70.0, 30.0, 5.0),
    (20.0, 90.0, 55.0, 35.0),
    (0.0, 90.0, 55.0, 5.0),
    (20.0, 70.0, 30.0, 35.0),
)
#: above this many samples the global search runs on a spread subset, then polishes on all
SEARCH_SUBSET = 200
#: an axis known worse than this (1 σ) is not identified: refuse rather than report it
MAX_AXIS_SD_DEG = 15.0
#: Ipopt statuses that mean the fit converged
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: minima of the search whose objectives (a chi-square of the whitened residuals) lie within this of the
#: lowest are ones the rows cannot tell apart (a likelihood ratio under e^2): of those, the one nearest the
#: nominal axes wins. Rows that move one joint at a time from neutral (a run log's DF/PF, then IN/EV) fit the
#: TTJ and STJ swapped about as well as the right way round
TIE_CHI2 = 4.0
log = logging.getLogger(__name__)


@dataclass
class Identification:
    model: PatientModel
    sd_deg: dict[str, float]
    ci95_deg: dict[str, float]
    rms_rotation_deg: float
    rms_position_mm: float | None
    n_samples: int
    estimator: str
    solver_status: str
    solve_time_s: float
    objective: float
    alpha_deg: np.ndarray
    beta_deg: np.ndarray
    rotation_residual_deg: np.ndarray  # (n,) per-sample orientation misfit
    position_residual_mm: np.ndarray | None
    cov_axes_rad2: np.ndarray  # 4×4 covariance of (θz, θy, φz, φy), rig frame
    starts: list[dict] = field(default_factory=list)
    lines: dict | None = None
    converged: bool = True
    status_note: str | None = None
    #: a refit with more data: its verdict against the model it refines (identification.refinement)
    refinement: Refinement | None = None


def rig_frame_angles(angles_deg: tuple[float, float, float, float], side: str) -> np.ndarray:
    """Axis angles (radians) of the rig-frame axes for given anatomical angles."""
    tz, ty, pz, py = np.radians(angles_deg)
    T, S = kin.axis_from_angles(tz, ty), kin.axis_from_angles(pz, py)
    if side == "left":
        T, S = kin.mirror_z(T), kin.mirror_z(S)
    return np.array([*kin.angles_from_axis(T), *kin.angles_from_axis(S)])


def check_excitation(session: Session, encoders: EncoderModel) -> None:
    """Refuse designs that cannot identify the axes, saying which excitation is missing."""
    n = session.n
    if n < 4:
        raise Degenerate(f"{session.source}: only {n} sample(s); at least 4 are needed (3 equations per sample, "
                         f"2 new unknowns per sample plus 4 shared axis angles) and 16 or more are advisable")
    step = max(encoders.gimbal_step_deg, 0.01)
    span_psi = float(np.ptp(session.psi_deg))
    span_theta = float(np.ptp(session.theta_deg))
    biggest = float(np.max(np.abs(np.column_stack([session.psi_deg, session.theta_deg]))))
    if biggest < 4 * step or biggest < 1.0:
        raise Degenerate(f"{session.source}: the gimbals never moved more than {biggest:.3g} deg from neutral, too little "
                         f"for encoders that resolve {step:.3g} deg (were the angles logged in radians?); "
                         f"move both gimbals through at least ±5 deg")
    missing = []
    if span_psi < 4 * step:
        missing.append(f"the outer gimbal psi (range {span_psi:.3g} deg)")
    if span_theta < 4 * step:
        missing.append(f"the inner gimbal theta (range {span_theta:.3g} deg)")
    if missing:
        raise Degenerate(f"{session.source}: no excitation of {' and '.join(missing)}: rotating about one gimbal cannot "
                         f"separate the two ankle axes; vary both gimbals (e.g. --pattern paper or grid:15:5)")


def _initial_lengths(x_ax: np.ndarray, heel: np.ndarray) -> np.ndarray:
    """Start for ab, bc, cP: a vertical chain above the mean heel point (about the paper's 75 mm)."""
    P0 = heel.mean(axis=0)
    return np.concatenate([P0 + [0, 75.0, 0], [0, -30.0, 0], [0, -45.0, 0]])


def _solve_once(session_meas: np.ndarray, heel: np.ndarray | None, sigma_rad: np.ndarray, sigma_p: float,
                d_mm: float, estimator: str, x0: np.ndarray, constrained: bool = True) -> tuple[np.ndarray, float, str, float]:
    n = len(session_meas)
    solver, lay = build_solver(n, heel is not None, estimator, constrained)
    lbx, ubx = bounds(lay)
    p = pack_parameters(np.radians(session_meas), sigma_rad, heel, sigma_p, d_mm, estimator)
    t0 = time.perf_counter()
    kw = {"x0": x0, "p": p, "lbx": lbx, "ubx": ubx}
    if getattr(solver, "_lbg", None):
        kw.update(lbg=solver._lbg, ubg=solver._ubg)
    sol = solver(**kw)
    dt = time.perf_counter() - t0
    status = solver.stats()["return_status"]
    return np.asarray(sol["x"]).ravel(), float(sol["f"]), status, dt


def _x0(ax_rig: np.ndarray, meas_deg: np.ndarray, heel: np.ndarray | None) -> np.ndarray:
    q = initial_joint_angles(ax_rig, meas_deg)
    parts = [ax_rig, q.reshape(-1)]
    if heel is not None:
        L = _initial_lengths(ax_rig, heel)
        parts += [L, [np.linalg.norm(L[3:6]), np.linalg.norm(L[6:9])]]
    return np.concatenate(parts)


def anatomical_deg(ax_rig: np.ndarray, side: str) -> list[float]:
    """Rig-frame axis angles (rad) → right-foot-frame angles (deg), for the record of the starts."""
    out = []
    for z, y in (ax_rig[:2], ax_rig[2:4]):
        u = kin.axis_from_angles(z, y)
        u = kin.mirror_z(u) if side == "left" else u
        out += [round(math.degrees(a), 4) for a in kin.angles_from_axis(u)]
    return out


def search_starts(meas_deg: np.ndarray, side: str, fallback: bool = False):
    """The starts of the global search, rig frame (rad). First the closed-form estimate
    (:func:`identification.axes_estimate.algebraic_axes`, which needs no start) and the nominal
    axes; the rest of the fixed anatomically spread set only if neither converged (``fallback``)."""
    if not fallback:
        yield "closed-form", algebraic_axes(np.radians(meas_deg), side)
        yield "nominal", rig_frame_angles(STARTS_DEG[0], side)
    else:
        for start in STARTS_DEG[1:]:
            yield "fixed", rig_frame_angles(start, side)


def spread_subset(n: int, k: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, k).round().astype(int))


@dataclass
class _Problem:
    """What every solve of one identification shares: the readings (deg; rest-corrected), heel
    points, weights and options."""

    source: str
    meas: np.ndarray
    heel: np.ndarray | None
    sigma_rad: np.ndarray
    sigma_p: float
    d_mm: float
    estimator: str
    side: str

    def solve(self, x0: np.ndarray, rows: np.ndarray | None = None, constrained: bool = True):
        """One Ipopt solve on all rows or on ``rows``: (x, objective, status, seconds)."""
        meas = self.meas if rows is None else self.meas[rows]
        heel = self.heel if rows is None or self.heel is None else self.heel[rows]
        return _solve_once(meas, heel, self.sigma_rad, self.sigma_p, self.d_mm, self.estimator, x0, constrained)


@casadi_serial
def identify(session: Session, encoders: EncoderModel | None = None, *, d_mm: float = 75.0, side: str = "right",
             estimator: str = "ml", heel_sigma_mm: float | None = None) -> Identification:
    """Identify the patient's axes from ``session`` (see module docstring): check the excitation,
    search on a spread subset, fit every row, estimate the rest offsets, check the chain length,
    then the uncertainty and the model."""
    if estimator not in ESTIMATORS:
        raise BadInput(f"unknown estimator {estimator!r}; expected one of {', '.join(ESTIMATORS)}", where="--estimator")
    if not (math.isfinite(d_mm) and d_mm > 0):
        raise BadInput(f"expected a positive distance in mm, got {d_mm:g}", where="--d-mm")
    # default: the paper's encoders with the rest model the session's comments name (an
    # ``# servo_rest: edge-outward`` line from hil.acquire; simulated sessions: uniform)
    enc = encoders or EncoderModel.for_session(session.comments)
    check_excitation(session, enc)
    raw = np.column_stack([session.psi_deg, session.theta_deg, session.phi_deg])
    # edge rest model: the gimbal readings are off by s_i·δ_g (s_i = ±1 the side the count was
    # entered from, δ_g the rest offset of gimbal g), δ and the spread around it estimated below
    rest = (_RestFit(enc, raw, side, session.group) if enc.rest == "edge-outward" and enc.gimbal_counts_per_rev
            else None)
    prob = _Problem(session.source, raw if rest is None else rest.corrected(), session.heel_mm,
                    np.radians(enc.sigma_deg()) if rest is None else rest.sigma_rad,
                    heel_sigma_mm if heel_sigma_mm is not None else enc.heel_sigma_mm(), d_mm, estimator, side)
    n = session.n
    sub = spread_subset(n, SEARCH_SUBSET) if n > SEARCH_SUBSET else np.arange(n)
    x, f, status, tried, total_time = _global_search(prob, sub)
    polish_record = None
    if n > SEARCH_SUBSET:
        x, f, status, polish_record, dt = _fit_all_rows(prob, x, f, status, len(sub))
        total_time += dt
    lay = NlpLayout(n, prob.heel is not None)
    refit = None
    if rest is not None:
        x, f, refit_status, prob.meas, prob.sigma_rad, dt = rest.refine(x, prob.heel, prob.sigma_p, d_mm, estimator, lay)
        total_time += dt
        if refit_status is None:    # the last refit was the Levenberg-Marquardt polish, not Ipopt
            refit = "Levenberg-Marquardt (identification.polish)"
        else:
            status = refit_status
    if prob.heel is not None:
        _check_chain_length(prob, x, f, lay)

    # --- uncertainty --------------------------------------------------------------------
    # a servo rests where it rested before: a revisited pose of a rig session re-reads the same
    # errors, so its samples count once (information.covariance ``groups``)
    groups = info.repeat_groups(raw, session.group) if rest is not None else None
    meas, heel, sigma_rad, sigma_p = prob.meas, prob.heel, prob.sigma_rad, prob.sigma_p
    p = pack_parameters(np.radians(meas), sigma_rad, heel, sigma_p, d_mm, estimator)
    cv = info.covariance(x, p, lay, estimator, np.radians(meas), sigma_rad,
                         extra_jac=None if rest is None else rest.jacobian(x, lay, meas, sigma_rad, estimator),
                         extra_prior=None if rest is None else rest.prior(), groups=groups)
    cov_axes = cv["cov"][:4, :4]
    ut = info.axis_uncertainty((x[0], x[1]), cov_axes[:2, :2])
    us = info.axis_uncertainty((x[2], x[3]), cov_axes[2:, 2:])
    if not (np.isfinite(ut.sd_deg) and np.isfinite(us.sd_deg)) or max(ut.sd_deg, us.sd_deg) > MAX_AXIS_SD_DEG \
            or cv["min_axis_information"] <= 0:
        raise Degenerate(_undetermined_message(session.source, x, lay, meas, ut.sd_deg, us.sd_deg))
    converged, status_note = _convergence(status, cv, refit)
    return _report(prob, enc, rest, x, f, status, lay, cv, ut, us, total_time, tried, polish_record, groups,
                   converged, status_note)


def _global_search(prob: _Problem, sub: np.ndarray) -> tuple[np.ndarray, float, str, list[dict], float]:
    """Ipopt on the rows ``sub`` from each start of :func:`search_starts` (the fixed set only if
    neither the closed-form nor the nominal start converged); the lowest converged objective wins, or
    of those within ``TIE_CHI2`` of it the one nearest the nominal axes.
    Returns (x, objective, status, the record of every start, seconds)."""
    heel = prob.heel[sub] if prob.heel is not None else None
    tried: list[dict] = []
    found: list[tuple[np.ndarray, float, str]] = []
    total_time = 0.0
    for fallback in (False, True):
        if fallback and found:
            break
        for kind, ax0 in search_starts(prob.meas[sub], prob.side, fallback):
            label = {"kind": kind, "start_deg": anatomical_deg(ax0, prob.side)}
            try:
                x, f, status, dt = prob.solve(_x0(ax0, prob.meas[sub], heel), sub)
            except RuntimeError as exc:  # CasADi evaluation errors
                tried.append({**label, "status": f"error: {exc}"})
                continue
            total_time += dt
            tried.append({**label, "status": status, "objective": f})
            if status in CONVERGED:
                found.append((x, f, status))
    if not found:
        raise SolverFailure(f"{prob.source}: Ipopt did not converge from any of {len(tried)} starts "
                            f"({'; '.join(t['status'] for t in tried)})")
    return (*pick_minimum(found, prob.side), tried, total_time)


def pick_minimum(found: list[tuple[np.ndarray, float, str]], side: str) -> tuple[np.ndarray, float, str]:
    """Of the search's converged (x, objective, status): the lowest objective, or of those within
    ``TIE_CHI2`` of it (the rows cannot tell them apart) the one nearest the nominal axes."""
    lowest = min(f for _, f, _ in found)
    return min((c for c in found if c[1] <= lowest + TIE_CHI2), key=lambda c: (_off_nominal(c[0], side), c[1]))


def _off_nominal(x: np.ndarray, side: str) -> float:
    """How far the axes of a search result lie from the nominal ones (rad, the two angles summed)."""
    nom = rig_frame_angles(STARTS_DEG[0], side)
    out = 0.0
    for k in (0, 2):
        u, v = kin.axis_from_angles(x[k], x[k + 1]), kin.axis_from_angles(nom[k], nom[k + 1])
        out += math.acos(min(1.0, abs(float(np.dot(u, v)))))
    return out


def _fit_all_rows(prob: _Problem, x: np.ndarray, f: float, status: str, search_rows: int):
    """From the subset's optimum to every row: the block-arrow Levenberg-Marquardt polish
    (orientation only; linear in n), else (positions, or no convergence) one Ipopt solve.
    Returns (x, objective, status, the polish record or None, seconds)."""
    meas, heel = prob.meas, prob.heel
    n = len(meas)
    total_time, record = 0.0, None
    if heel is None:
        t0 = time.perf_counter()
        p_all = pack_parameters(np.radians(meas), prob.sigma_rad, None, prob.sigma_p, prob.d_mm, prob.estimator)
        data = sample_data(p_all, n)[:18]
        pr = polish(x[:4], initial_joint_angles(x[:4], meas), data, prob.estimator)
        total_time += time.perf_counter() - t0
        record = {"rows": n, "search_rows": search_rows, "method": "Levenberg-Marquardt with the joint angles "
                  "eliminated (identification.polish)", "iterations": pr.iterations, "converged": pr.converged}
        if pr.converged:
            return pr.x, pr.objective, status, record, total_time
        record["note"] = "did not converge; polished with Ipopt instead"
    x0 = _x0(x[:4], meas, heel)
    if heel is not None:
        x0[-11:] = x[-11:]
    x, f, status, dt = prob.solve(x0)
    total_time += dt
    if status not in CONVERGED:
        raise SolverFailure(f"{prob.source}: Ipopt failed polishing the best start on all {n} samples ({status})")
    return x, f, status, record, total_time


def _check_chain_length(prob: _Problem, x: np.ndarray, f: float, lay: NlpLayout) -> None:
    """Did the bound L1 + L2 ≤ d cut into the fit? Refuse (``--d-mm``) when the data need a longer chain."""
    l1, l2 = x[lay.aux()]
    if l1 + l2 > prob.d_mm * (1 - 1e-6):
        xu, fu, _, _ = prob.solve(x, constrained=False)
        L = xu[lay.lengths()]
        need = float(np.linalg.norm(L[3:6]) + np.linalg.norm(L[6:9]))
        if need > prob.d_mm * (1 + 1e-4) and fu < f - 1e-3 * max(1.0, abs(f)):
            raise BadInput(f"--d-mm {prob.d_mm:g} is smaller than the data allow: with the hinge points on the "
                           f"identified axes the chain needs L1 + L2 >= {need:.2f} mm (infeasible)", where="--d-mm")


def canonical_angles(ax_rig: np.ndarray, q: np.ndarray, side: str) -> tuple[tuple[float, float, float, float],
                                                                               np.ndarray, np.ndarray]:
    """The reported representative of each axis (anatomical frame, docs/formats.md#model-json) of the rig-frame
    angles ``ax_rig`` (rad), and the joint angles ``q`` (n, 2, rad) in degrees with its sign."""
    mirror = kin.mirror_z if side == "left" else (lambda v: np.asarray(v, float))
    T_rig, S_rig = kin.axis_from_angles(ax_rig[0], ax_rig[1]), kin.axis_from_angles(ax_rig[2], ax_rig[3])
    T_can, tz, ty = canonical_axis(mirror(T_rig), TTJ_NOMINAL_DEG)
    S_can, pz, py = canonical_axis(mirror(S_rig), STJ_NOMINAL_DEG)
    sa = 1.0 if float(mirror(T_can) @ T_rig) > 0 else -1.0  # joint angles follow the axis sign
    sb = 1.0 if float(mirror(S_can) @ S_rig) > 0 else -1.0
    q = np.asarray(q, float).reshape(-1, 2)
    return (tz, ty, pz, py), np.degrees(q[:, 0]) * sa, np.degrees(q[:, 1]) * sb


def _report(prob: _Problem, enc: EncoderModel, rest, x, f, status, lay, cv, ut, us, total_time, tried, polish_record,
            groups, converged, status_note) -> Identification:
    """The model (canonical axes, anatomical frame, hinge lines) and the record of the fit."""
    meas, heel, sigma_rad, sigma_p, d_mm = prob.meas, prob.heel, prob.sigma_rad, prob.sigma_p, prob.d_mm
    estimator, side = prob.estimator, prob.side
    n = lay.n
    cov_axes = cv["cov"][:4, :4]
    q = x[lay.joint()].reshape(n, 2)
    T_rig = kin.axis_from_angles(x[0], x[1])
    S_rig = kin.axis_from_angles(x[2], x[3])
    mirror = kin.mirror_z if side == "left" else (lambda v: np.asarray(v, float))
    (tz, ty, pz, py), alpha_deg, beta_deg = canonical_angles(x[:4], q, side)

    Rr = rotation_errors(platform_rotations(np.radians(meas)), axis_rotations(T_rig, q[:, 0]) @ axis_rotations(S_rig, q[:, 1]))
    rot_res = np.degrees(np.linalg.norm(Rr, axis=1))
    pos_res = None
    positions = None
    lines = None
    if heel is not None:
        L = x[lay.lengths()]
        pos_res = np.linalg.norm(cv["residual_pos"], axis=1) * sigma_p
        ab, bc, cP = L[0:3], L[3:6], L[6:9]
        P0 = ab + bc + cP
        b_pt, c_pt = ab, ab + bc
        lines = {
            "ttj_line": {"point_mm": _nearest_on_line(b_pt, T_rig, P0), "direction": T_rig},
            "stj_line": {"point_mm": _nearest_on_line(c_pt, S_rig, P0), "direction": S_rig},
            "heel_neutral_mm": P0,
        }
        # positions in the anatomical frame (mirrored back for a left foot)
        lines = {k: ({kk: mirror(vv).round(6).tolist() for kk, vv in v.items()} if isinstance(v, dict)
                     else mirror(v).round(6).tolist()) for k, v in lines.items()}
        lines["chain_length_mm"] = float(np.linalg.norm(bc) + np.linalg.norm(cP))
        positions = Positions(tuple(mirror(ab).round(6)), tuple(mirror(bc).round(6)), tuple(mirror(cP).round(6)), float(d_mm))

    fit = {
        "n_samples": n,
        "estimator": estimator,
        "loss": "l2",  # robust losses / backlash offsets: identification.robust.identify_robust
        "rms_residual": float(np.sqrt(np.mean(rot_res ** 2))),
        "rms_residual_unit": "deg (orientation misfit per sample)",
        "solver_status": status,
        "converged": converged,
        "status_note": status_note,
        "solve_time_s": total_time,
        "objective": f,
        "chi2": cv["chi2"],
        "dof": cv["dof"],
        "residual_variance_ratio": cv.get("residual_ratio", cv["s2"]),
        "sd_scale": round(math.sqrt(cv["s2"]), 4),
        "weights": {"sigma_deg": np.degrees(sigma_rad).round(6).tolist(),
                    "heel_sigma_mm": sigma_p if heel is not None else None,
                    "rest": {"model": enc.rest} if rest is None else rest.record(cv),
                    "note": ("residuals divided by each measurement's resolution: quantisation step/sqrt(12) (+ noise, play)"
                             if rest is None else
                             "gimbal readings corrected by s_i*delta_g (s_i = +-1 the side the count was entered from, "
                             "delta_g = (1/2 - coast) step the rest offset of gimbal g, estimated with the axes) and "
                             "weighted by the spread estimated from the residuals; platform: step/sqrt(12) (+ noise, play)")},
        "starts": tried,
    }
    if polish_record is not None:
        fit["polish"] = polish_record
    if groups is not None:
        n_poses = len(np.unique(groups))
        fit["revisits"] = {"poses": n_poses, "samples": n,
                           "note": "samples of one acquisition with identical gimbal readings are revisits of one "
                                   "pose; their reading errors repeat (the servo rests where it rested before), so "
                                   "the uncertainty counts each pose once (correlation 1 within a pose)"}
    if pos_res is not None:
        fit["rms_position_residual_mm"] = float(np.sqrt(np.mean(pos_res ** 2)))
    extra = {
        "samples": [{"alpha_deg": a, "beta_deg": b, "residual_deg": e} for a, b, e in
                    zip(*(np.round(v, 6).tolist() for v in (alpha_deg, beta_deg, rot_res)))],
        "fit": fit,
        "ttj_extra": {"sd_deg": ut.sd_deg},
        "stj_extra": {"sd_deg": us.sd_deg},
        "covariance_axes_deg2": (np.degrees(np.degrees(cov_axes))).round(9).tolist(),
    }
    if lines is not None:
        extra["positions_extra"] = lines
    model = PatientModel(tz, ty, pz, py, side=side, positions=positions, ttj_ci95_deg=ut.ci95_deg,
                         stj_ci95_deg=us.ci95_deg, extra=extra)
    return Identification(model, {"ttj": ut.sd_deg, "stj": us.sd_deg}, {"ttj": ut.ci95_deg, "stj": us.ci95_deg},
                          fit["rms_residual"], fit.get("rms_position_residual_mm"), n, estimator, status, total_time, f,
                          alpha_deg, beta_deg, rot_res, pos_res, cov_axes, tried, lines, converged, status_note)


class _RestFit:
    """Per-gimbal servo rest offset of an ``edge-outward`` session, estimated with the axes.

    Each gimbal entered its count from the side s_i = ±1 (:meth:`EncoderModel.rest_signs`) and
    came to rest ``coast_g`` counts past that edge, so reading − true = s_i·δ_g with
    δ_g = (½ − coast_g)·step, the same for every sample of gimbal g. δ_ψ, δ_θ are two extra shared
    unknowns: after the global search on the readings corrected by the start value (the twin's
    coast), a variable-projection loop alternates a Gauss-Newton step of δ (the α_i, β_i and axes
    eliminated: the step of the joint problem) with a re-fit of the main problem on the corrected
    readings (orientation only: the Levenberg-Marquardt polish from the last optimum, a few cheap
    steps; with heel points, or if that does not converge, a warm-started Ipopt solve). The spread of the rest position around the offset is not assumed either:
    it starts conservative (uniform over the half count past the edge) and is re-estimated each
    iteration from the gimbal residuals by the moment equation E[Σr_g²] = Σr_g², where the
    expectation accounts for the weights the fit used being wrong (:meth:`spread_from_residuals`;
    the fitted unknowns' share of the residual is not counted as spread), with a secant step
    against the re-weighting's feedback, floored at ``EDGE_SPREAD_FLOOR_COUNTS``; the platform keeps
    its quantisation σ. (A plain fixed point σ_g² ← σ_g²·Σr²/Σ(1 − h) converges only as fast as the
    platform's share of the residual allows.) With the paper's estimator the
    spread comes from its own residuals, E[rᵀr] = tr((I − P)Ω) (an orthogonal projection), linear in
    the readings' variances. The reported covariance
    marginalises the axes over δ (two more unknowns, two fewer degrees of freedom). A session combined
    from several acquisitions (``Session.group``, e.g. the two stages of a sequential design) gets a
    pair δ_ψ, δ_θ per acquisition: the coast differs between runs of the same rig by more than the
    spread, so one shared pair would bias the axes and make
    the reported sd too small."""

    MAX_ITER = 12
    TOL_DELTA_COUNTS = 1e-3
    TOL_SPREAD = 1e-2

    def __init__(self, enc: EncoderModel, raw_deg: np.ndarray, side: str = "right", group: np.ndarray | None = None):

        self.enc, self.raw, self.side = enc, raw_deg, side
        self.step = enc.gimbal_step_deg
        self.signs = enc.rest_signs(raw_deg)
        # prior of each gimbal's coast (the encoder model's: by default uniform over the half count)
        self.prior_delta_counts = 0.5 - np.asarray(enc.coast_prior_counts, float)
        self.prior_sd_counts = np.asarray(enc.coast_prior_sd_counts, float)
        self.enc_prior_source = enc.coast_prior_source
        self.group = np.zeros(len(raw_deg), int) if group is None else np.asarray(group, int)
        self.m = int(self.group.max()) + 1                   # acquisitions, each with its own (δ_ψ, δ_θ)
        self.delta_counts = np.tile(self.prior_delta_counts, (self.m, 1))
        self.extra2 = np.radians(enc.sigma_deg()[:2]) ** 2 - np.radians(self.step * enc.edge_coast_sd_counts) ** 2
        self.spread_counts = EDGE_SPREAD_START_COUNTS
        self.iterations = 0
        self.converged = False
        self._set_sigma()

    def _set_sigma(self) -> None:
        s = np.radians(self.enc.sigma_deg())
        s[:2] = np.sqrt(np.radians(self.step * self.spread_counts) ** 2 + np.maximum(self.extra2, 0.0))
        self.sigma_rad = s

    def corrected(self) -> np.ndarray:
        out = self.raw.copy()
        out[:, :2] -= self.signs * self.delta_counts[self.group] * self.step
        return out

    def jacobian(self, x, lay, meas_deg, sigma_rad, estimator) -> np.ndarray:
        """(n, 3, 2m) ∂r_i/∂δ_{a,g} with δ in radians (corrected reading = reading − s_i·δ_{a(i),g};
        columns 2a, 2a+1 for acquisition a)."""
        n = lay.n
        Jm = info.measurement_jacobian(estimator).map(n, "serial")(
            x[lay.axes()], x[lay.joint()].reshape(n, 2).T, np.radians(meas_deg).T, sigma_rad)
        Jm = np.asarray(Jm).reshape(3, n, 3).transpose(1, 0, 2)   # (n, 3 residuals, 3 readings)
        J = np.zeros((n, 3, 2 * self.m))
        for a in range(self.m):
            rows = self.group == a
            J[rows, :, 2 * a:2 * a + 2] = -Jm[rows, :, :2] * self.signs[rows, None, :]
        return J

    def prior(self) -> tuple[np.ndarray, np.ndarray]:
        """(δ − δ₀, sd) of the Gaussian prior on δ, radians (``EncoderModel.coast_prior_*``)."""
        to_rad = math.radians(self.step)
        return ((self.delta_counts - self.prior_delta_counts).ravel() * to_rad,
                np.tile(self.prior_sd_counts * to_rad, self.m))

    def spread_from_residuals(self, cv: dict) -> float:
        """Rest spread variance (counts²) that makes the expected squared residuals equal the observed.

        With d_g = (v + e_g)/σ_g² the ratio of the true to the assumed error variance of gimbal g
        (v the spread variance sought, e_g the rest of its error variance, σ_g² what the fit used),
        ``E[Σ r_g²] = Σ_g a_g·d_g + b`` (:func:`identification.information.residual_expectation`:
        a_g what gimbal g's errors leave in the gimbal residuals, b the platform's, the heel's and
        the prior's share), which is linear in v. Returns v in counts², unfloored: negative when
        the residuals are smaller than the other errors alone explain."""
        ex = cv["residual_expectation"]
        to_counts2 = (math.degrees(1.0) / self.step) ** 2
        e = np.maximum(self.extra2, 0.0)
        if "paper_per_variance" in ex:
            # the paper's estimator: its own residuals, E[Σr²] = Σ_c a_c·σ_c² + heel part (a_c per unit
            # variance of reading c; gimbal variance v + e_g, platform its quantisation). Estimating the
            # spread from ML-whitened residuals at the *paper's* solution instead can make the loop cycle
            a = ex["paper_per_variance"]
            v = ((ex["paper_sum_r2"] - ex["paper_other"] - a[2] * self.sigma_rad[2] ** 2 - float(np.sum(a[:2] * e)))
                 / max(float(np.sum(a[:2])), 1e-300))
            return v * to_counts2
        T, tp = ex["T"], ex["t_prior"]
        obs = float(np.sum(cv["residual_rot"][:, :2] ** 2))
        a = T[:2, :2].sum(axis=0)
        b = float(T[:2, 2:].sum() + tp[:2].sum())
        s2 = self.sigma_rad[:2] ** 2
        v = (obs - b - float(np.sum(a * e / s2))) / max(float(np.sum(a / s2)), 1e-300)
        return v * to_counts2

    def refine(self, x, heel, sigma_p, d_mm, estimator, lay):

        total, f, status = 0.0, math.nan, ""
        meas = self.corrected()
        k = len(shared_indices(lay))
        prev = None                            # (spread² used, its estimate) of the previous iteration
        for it in range(self.MAX_ITER):
            p = pack_parameters(np.radians(meas), self.sigma_rad, heel, sigma_p, d_mm, estimator)
            cv = info.covariance(x, p, lay, estimator, np.radians(meas), self.sigma_rad,
                                 extra_jac=self.jacobian(x, lay, meas, self.sigma_rad, estimator),
                                 extra_prior=self.prior(), variance_terms=True)
            d_step = (np.degrees(cv["step_shared"][k:k + 2 * self.m]) / self.step).reshape(self.m, 2)   # counts
            # the estimate depends on the weights it was made with (the feedback can be strongly
            # negative: a damped oscillation); a secant step on v ↦ estimate(v) lands on the fixed point
            v_used, v_est = self.spread_counts ** 2, self.spread_from_residuals(cv)
            v_next = v_est
            if prev is not None and abs(v_used - prev[0]) > 1e-12:
                slope = float(np.clip((v_est - prev[1]) / (v_used - prev[0]), -0.95, 0.8))
                v_next = v_used + (v_est - v_used) / (1.0 - slope)
            prev = (v_used, v_est)
            new_spread = max(math.sqrt(max(v_next, 0.0)), EDGE_SPREAD_FLOOR_COUNTS)
            # converged when δ moves by < 0.001 count (its sd is 0.05-0.14) and the spread by < 1 % (its own
            # sampling error is tens of per cent): the paper estimator's loop, whose δ and spread are coupled
            # through the prior's weight, otherwise creeps to the iteration limit
            done = np.max(np.abs(d_step)) < self.TOL_DELTA_COUNTS and abs(new_spread / self.spread_counts - 1) < self.TOL_SPREAD
            self.delta_counts = np.clip(self.delta_counts + d_step, -0.5, 0.5)
            self.spread_counts = new_spread
            self._set_sigma()
            self.iterations = it + 1
            log.debug("rest offset iteration %d: delta %s counts, step %s, spread %.4f, f %.6g",
                      it, self.delta_counts.round(4), d_step.round(4), new_spread, f)
            meas = self.corrected()
            if heel is None:  # orientation only: Levenberg-Marquardt from the last optimum, 1-3 cheap steps
                t0 = time.perf_counter()
                p = pack_parameters(np.radians(meas), self.sigma_rad, None, sigma_p, d_mm, estimator)
                pr = polish(x[lay.axes()], x[lay.joint()].reshape(-1, 2), sample_data(p, lay.n)[:18], estimator)
                total += time.perf_counter() - t0
                if pr.converged:
                    x, f, status = pr.x, pr.objective, None
                    if done:
                        self.converged = True
                        break
                    continue
            xs, fs, sts, dt = _solve_once(meas, heel, self.sigma_rad, sigma_p, d_mm, estimator, x)
            total += dt
            ok = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small")
            if sts not in ok:  # warm start failed: every start of the global search again, keep the best
                warm = (xs, fs, sts) if np.isfinite(fs) else None
                cand = []
                rows = spread_subset(len(meas), SEARCH_SUBSET) if len(meas) > SEARCH_SUBSET else np.arange(len(meas))
                for _, ax0 in (*search_starts(meas[rows], self.side), *search_starts(meas[rows], self.side, True)):
                    x0 = _x0(ax0, meas, heel)
                    if heel is not None:
                        x0[-11:] = x[-11:]
                    try:
                        r = _solve_once(meas, heel, self.sigma_rad, sigma_p, d_mm, estimator, x0)
                    except RuntimeError:
                        continue
                    total += r[3]
                    if r[2] in ok:
                        cand.append(r[:3])
                if cand:
                    xs, fs, sts = min(cand, key=lambda c: c[1])
                elif warm is not None:  # iteration limit near the optimum: keep it, say so in the status
                    xs, fs, sts = warm
                    sts = "Solved_To_Acceptable_Level" if sts == "Maximum_Iterations_Exceeded" else sts
            if not np.isfinite(fs):
                raise SolverFailure(f"Ipopt failed re-solving with the estimated servo rest offset ({sts})")
            x, f, status = xs, fs, sts
            if done:
                self.converged = True
                break
        return x, f, status, meas, self.sigma_rad, total

    def record(self, cv: dict) -> dict:
        k = cv["cov"].shape[0] - 2 * self.m
        sd = (np.degrees(np.sqrt(np.clip(np.diag(cv["cov"])[k:], 0, None))) / self.step).reshape(self.m, 2)
        one = self.m == 1                                   # one acquisition: (ψ, θ); else one pair each

        def out(a: np.ndarray) -> list:
            return a.round(4).tolist()[0] if one else a.round(4).tolist()

        return {"model": "edge-outward", "estimated": True,
                "offset_counts": out(self.delta_counts),
                "offset_sd_counts": out(sd),
                "coast_counts": out(0.5 - self.delta_counts),
                "spread_sd_counts": round(float(self.spread_counts), 4),
                "prior_coast_counts": {"mean": (0.5 - self.prior_delta_counts).round(4).tolist(),
                                       "sd": self.prior_sd_counts.round(4).tolist(),
                                       "source": self.enc_prior_source},
                "spread": "estimated from the residuals (moment equation under the fit's own weights), floor "
                          "EDGE_SPREAD_FLOOR_COUNTS",
                "entry_side_counts": {"+1": int(np.sum(self.signs[:, 0] > 0) + np.sum(self.signs[:, 1] > 0)),
                                      "-1": int(np.sum(self.signs < 0))},
                "iterations": self.iterations, "converged": self.converged,
                "acquisitions": self.m,
                "note": "reading - true = s_i * offset_g (counts), s_i = +1 for a count >= 0 (entered from below), "
                        "-1 below; coast = 1/2 - offset past the entry edge; (psi, theta)"
                        + ("" if one else ", one pair per combined acquisition, in the order given")}


#: a final Gauss-Newton step of the axes smaller than this many of their sd counts as converged
STEP_TOL_SD = 1e-3


def _convergence(status: str, cv: dict, refit: str | None = None) -> tuple[bool, str | None]:
    """Is the reported point an optimum? Ipopt's own success, or (when Ipopt stopped on another
    status, e.g. ``Search_Direction_Becomes_Too_Small`` near a non-zero-residual optimum, or when
    the last refit was ``refit``, not Ipopt) a Gauss-Newton step of the shared unknowns, α_i and
    β_i eliminated, below ``STEP_TOL_SD`` of their sd: the first-order conditions hold to well
    inside the statistical precision."""
    sd = np.sqrt(np.clip(np.diag(cv["cov"])[:4], 1e-300, None))
    ratio = float(np.max(np.abs(cv["step_shared"][:4]) / sd))
    if refit is not None:
        ok = ratio < STEP_TOL_SD
        return ok, (f"{'' if ok else 'NOT CONVERGED: '}last refit with the rest offsets by {refit} (the search: "
                    f"Ipopt {status}); a further Gauss-Newton step would move the axes by {ratio:.1e} of their sd")
    if status in CONVERGED:
        return True, None
    if ratio < STEP_TOL_SD:
        return True, (f"Ipopt stopped with {status}; the point satisfies the optimality conditions to tolerance "
                      f"(a further Gauss-Newton step would move the axes by {ratio:.1e} of their sd)")
    return False, (f"NOT CONVERGED: Ipopt stopped with {status}; a further Gauss-Newton step would move the axes by "
                   f"{ratio:.3g} of their sd, so the reported axes and uncertainty are not those of the optimum")


def _undetermined_message(source: str, x: np.ndarray, lay, meas_deg: np.ndarray, sd_ttj: float, sd_stj: float) -> str:
    """Why the axes are not determined, at the best fit of all starts: which axis, how little the
    session turned the foot about each joint, and what excursions it used (advice beyond them)."""
    worst = "TTJ" if not (sd_ttj < sd_stj) else "STJ"
    sd = max(sd_ttj, sd_stj)
    q = np.degrees(x[lay.joint()].reshape(-1, 2))
    span_a, span_b = float(np.ptp(q[:, 0])), float(np.ptp(q[:, 1]))
    psi, theta = meas_deg[:, 0], meas_deg[:, 1]
    joint = "subtalar angle beta" if worst == "STJ" else "tibiotalar angle alpha"
    other = "tibiotalar angle alpha" if worst == "STJ" else "subtalar angle beta"
    own, oth = (span_b, span_a) if worst == "STJ" else (span_a, span_b)
    sd_txt = f"{sd:.3g} deg" if np.isfinite(sd) else "unbounded"
    return (f"{source}: the samples do not determine the {worst} axis (predicted error {sd_txt}, 1 sigma, at the best "
            f"fit of all starts): the {joint} varied over {own:.3g} deg (the {other} over {oth:.3g} deg) with psi "
            f"{psi.min():.3g}..{psi.max():.3g} deg and theta {theta.min():.3g}..{theta.max():.3g} deg, too little rotation "
            f"about that axis for these encoders; use larger excursions of both gimbals than these (as far as the "
            f"patient's range allows) or many more samples")


def _nearest_on_line(point: np.ndarray, direction: np.ndarray, target: np.ndarray) -> np.ndarray:
    u = direction / np.linalg.norm(direction)
    return point + u * float((target - point) @ u)
