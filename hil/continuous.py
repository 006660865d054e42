"""Continuous acquisition: every telemetry row recorded while the gimbals sweep through the poses.

Stop-and-go spends most of its time settling. Recording the 100 Hz telemetry while the rig sweeps
gives far more samples per minute; the price is that *when* each reading was taken matters (the
platform encoder may read the passive platform late), which ``identify`` handles
(:mod:`identification.continuous`: the lag is estimated and compensated).

* :func:`sweep_path` — jerk-limited rest-to-rest ruckig moves neutral → poses → neutral, no
  settling, sampled at the control rate; :func:`fill_sweep` — the poses forward, back, forward ...
  as far as the sweep fits a time budget;
* :func:`acquire_continuous` — ``ankle-ocp acquire --continuous`` on any :class:`~hil.base.Rig`:
  the sweep is streamed by the plan executor (:func:`hil.executor.run_plan`: limits, tracking
  error, faults, link watchdog, soft stop, Ctrl-C), and every telemetry row is written to the
  session CSV as it arrives, with the rig's telemetry time ``t_s``;
* :func:`simulate_telemetry` — the same sweep on the digital twin read offline through
  :class:`~ankle_ocp.encoders.EncoderModel` with a known platform lag (no motor dynamics).

The estimation itself (``Telemetry``, ``compensate``, ``estimate_lag``, ``identify_continuous``)
lives in :mod:`identification.continuous`.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from ankle_ocp.chain import ChainModel, solve_path
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.envelope import Envelope
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.plan import Plan
from ankle_ocp.formats.session import ACQUIRED_BY, ACQUISITION_KEY, CONTINUOUS, Session, SessionWriter
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.moves import GimbalState, move_to, rest_to_rest_path
from hil.acquire import check_pattern, default_rig_id, envelope_comment
from hil.base import RigError
from hil.executor import RunAborted, check_plan_fits_rig, run_plan
from hil.faultstop import stop_reason as fault_reason
from hil.stream import DEFAULT_TRACKING_LIMIT_DEG, Controls
from identification.continuous import Telemetry

#: the session comment ``identify`` recognises a continuous session by
ACQUISITION_COMMENT = (f"{ACQUISITION_KEY} {CONTINUOUS} (every telemetry row recorded while the gimbals sweep "
                       "jerk-limited through the poses without stopping; t_s is the rig's telemetry clock from the "
                       "first row; identify estimates the lag of the platform encoder behind the gimbal encoders)")
#: fsync the session at least this often (s, host time); rows are handed to the OS every period
SYNC_EVERY_S = 0.5


def _sweep(poses_deg: np.ndarray, limits: RigLimits | None = None):
    """(t, (ψ, θ), index of the pose each sample moves to (len(poses) = back to neutral), arrivals)."""
    return rest_to_rest_path(np.vstack([np.asarray(poses_deg, float).reshape(-1, 2), np.zeros((1, 2))]),
                             limits or RigLimits())


def sweep_path(poses_deg: np.ndarray, limits: RigLimits | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Jerk-limited path neutral → poses → neutral (rest-to-rest moves, no settling), sampled at the
    control rate: returns t (N,) and (ψ, θ) (N, 2)."""
    t, path, _, _ = _sweep(poses_deg, limits)
    return t, path


def fill_sweep(poses_deg: np.ndarray, limits: RigLimits | None, duration_s: float) -> np.ndarray:
    """The poses forward, then back in reverse order, then forward ... (the turning pose once), as
    many as the sweep through them *and back to neutral* fits in ``duration_s``. :class:`BadInput`
    when not even the first pose fits."""
    lim = limits or RigLimits()
    P = np.asarray(poses_deg, float)

    def move_s(a, b) -> float:
        return float(move_to(GimbalState.at_rest(a), GimbalState.at_rest(b), lim).t[-1])

    out: list[np.ndarray] = []
    prev, t = np.zeros(2), 0.0
    for leg in range(100_000):
        for p in (P if leg % 2 == 0 else P[::-1]):
            if out and np.allclose(p, out[-1]):
                continue                                  # the turning pose, not twice
            t_arrive = t + move_s(prev, p)
            if t_arrive + move_s(p, (0.0, 0.0)) > duration_s:
                if not out:
                    raise BadInput(f"{duration_s:g} s does not fit a sweep to the first pose and back "
                                   f"({t_arrive + move_s(p, (0.0, 0.0)):.2f} s)", where="--duration-s")
                return np.array(out)
            out.append(p)
            prev, t = p, t_arrive
    return np.array(out)


def sweep_plan(poses_deg: np.ndarray, limits: RigLimits | None = None):
    """The sweep as a :class:`~ankle_ocp.formats.plan.Plan` for :func:`hil.executor.run_plan`
    (segments ``sweep:K`` while moving to pose K, ``sweep:neutral`` on the way back)."""
    lim = limits or RigLimits()
    t, path, tgt, _ = _sweep(poses_deg, lim)
    n_poses = len(np.asarray(poses_deg))
    seg = [f"sweep:{k + 1}" if k < n_poses else "sweep:neutral" for k in tgt]
    n = len(t)
    return Plan(t, np.column_stack([path[:, 0], path[:, 1], np.zeros(n)]), np.zeros((n, 2)), seg, float(lim.dt))


def acquire_continuous(rig, pattern_deg, out_path: str | Path | None = None, *, limits: RigLimits | None = None,
                       duration_s: float | None = None, zero: bool = True, rig_id: str | None = None,
                       comments: list[str] | None = None, pattern_name: str = "pattern",
                       tracking_limit_deg: float | None = None, envelope: Envelope | None = None,
                       on_row: Callable[[int, object], None] | None = None,
                       progress: Callable[[float, float], None] | None = None,
                       echo: Callable[[str], None] | None = print, controls: Controls | None = None,
                       current_limit_a=None, consistency=None) -> Session:
    """Sweep through ``pattern_deg`` ((n, 2) ψ, θ; with ``duration_s`` forward/back/forward as far
    as fits, :func:`fill_sweep`) without stopping and record every telemetry row.

    The sweep is streamed by :func:`hil.executor.run_plan` (no run log) through the one streaming
    loop, so its checks (``envelope`` too) and its stop path apply unchanged. Every telemetry frame the rig delivered while its motors were
    enabled and no fault was latched (``rig.drain_telemetry()`` each period) becomes a session row
    ``psi_deg, theta_deg, phi_deg, t_s`` with ``t_s`` the telemetry clock from the first row; rows
    go to the OS every period and to the disk every :data:`SYNC_EVERY_S`. The file starts with the
    provenance comments of stop-and-go (``# rig_id:`` ...) and ``# acquisition: continuous``. On a
    stop: the rows so far stay, ``# stopped after N rows ...: reason``, then
    :class:`~hil.executor.RunAborted` (exit 3) or the KeyboardInterrupt again (exit 130).
    ``on_row(i, telemetry)`` is called for each recorded row; ``controls``: a stop request and a
    telemetry observer (:class:`hil.stream.Controls`); ``current_limit_a`` each motor's limit sent
    with the bounds (default :data:`hil.base.DEFAULT_CURRENT_LIMIT_A`); ``consistency`` whether the
    foot moves as a model of it predicts (:class:`~ankle_ocp.consistency.ModelConsistency`).
    """
    lim = limits or RigLimits()
    pattern = check_pattern(pattern_deg, lim)
    poses = fill_sweep(pattern, lim, duration_s) if duration_s is not None else pattern
    plan = sweep_plan(poses, lim)
    rows: list[tuple[float, float, float, float]] = []
    st = {"t0": None, "last": None, "synced": time.monotonic()}
    writer: SessionWriter | None = None

    if rig.info is None:
        rig.connect()
    try:
        check_plan_fits_rig(np.column_stack([plan.psi_deg, plan.theta_deg]), plan.dt, rig.info, "the sweep")
        rid = rig_id or default_rig_id(rig)
        backend = rig.info.backend if rig.info else "?"
        budget = f"; --duration-s {duration_s:g}" if duration_s is not None else ""
        head = [f"rig_id: {rid}",
                f"{ACQUIRED_BY}ankle-ocp acquire --continuous on {backend}; pattern {pattern_name} ({len(pattern)} "
                f"poses); sweep through {len(poses)} pose arrivals, {plan.duration:.2f} s planned{budget}",
                ACQUISITION_COMMENT, envelope_comment(envelope)] + list(comments or [])
        if consistency is not None:
            head.append(f"model consistency: {consistency.describe()}")
        if out_path is not None:
            writer = SessionWriter(Path(out_path), head)
    except BaseException:
        rig.close()
        raise

    def record(tms) -> None:
        for tm in tms:
            if not tm.enabled or tm.fault or (st["last"] is not None and tm.t_s <= st["last"]):
                continue                    # motors off / fault: not part of the sweep; no repeats
            if st["t0"] is None:
                st["t0"] = tm.t_s
            st["last"] = tm.t_s
            row = (tm.psi_deg, tm.theta_deg, tm.phi_deg, tm.t_s - st["t0"])
            rows.append(row)
            if writer is not None:
                writer.sample(*row, sync=False)
            if on_row is not None:
                on_row(len(rows) - 1, tm)
        if writer is not None:
            due = time.monotonic() - st["synced"] >= SYNC_EVERY_S
            writer.flush(sync=due)
            if due:
                st["synced"] = time.monotonic()

    stop_reason: str | None = None
    report = None
    try:
        try:
            # telemetry buffered before the sweep (an earlier acquisition on the same connection,
            # e.g. the stop-and-go first stage of a sequential design) is not part of this session
            rig.drain_telemetry()
            report = run_plan(rig, plan, lim, None, zero=zero, echo=None, plan_source="the sweep", envelope=envelope,
                              tracking_limit_deg=tracking_limit_deg or DEFAULT_TRACKING_LIMIT_DEG,
                              on_sample=lambda k, tm: record(rig.drain_telemetry()), progress=progress,
                              controls=controls, current_limit_a=current_limit_a, consistency=consistency)
        except RunAborted as exc:
            report = exc.report
            stop_reason = (report.stop_reason if report is not None else None) or str(exc)
            raise
        except KeyboardInterrupt as exc:
            stop_reason = fault_reason(exc)
            raise
        except RigError as exc:
            stop_reason = str(exc)
            raise
        finally:
            try:                                    # what arrived after the last period (or the stop)
                record(rig.drain_telemetry())
            except RigError:
                pass
            if writer is not None:
                if stop_reason is not None:
                    writer.comment(f"stopped after {len(rows)} rows ({rows[-1][3] if rows else 0.0:.2f} s of the "
                                   f"{plan.duration:.2f} s sweep): {stop_reason}")
                writer.close()
    except RunAborted:
        raise RunAborted(f"continuous acquisition stopped after {len(rows)} rows: {stop_reason}; soft stop done, "
                         f"motors disabled" + (f"; the rows so far are in {out_path}" if out_path else ""),
                         report, reason=stop_reason) from None

    arr = np.array(rows, float).reshape(-1, 4)
    session = Session(arr[:, 0], arr[:, 1], arr[:, 2], None, arr[:, 3], source=str(out_path or "acquire"),
                      comments=head)
    if echo is not None:
        span = arr[-1, 3] if len(arr) else 0.0
        rate = (len(arr) - 1) / span if span > 0 else 0.0
        track = f"; tracking RMS {report.rms_tracking_deg:.3f} deg" if report is not None else ""
        echo(f"recorded {len(rows)} telemetry rows over {span:.1f} s ({rate:.0f} Hz) while sweeping through "
             f"{len(poses)} pose arrivals{track}" + (f" -> {out_path}" if out_path is not None else ""))
    return session


def simulate_telemetry(truth: PatientModel, poses_deg: np.ndarray, lag_s: float = 0.04,
                       encoders: EncoderModel | None = None, limits: RigLimits | None = None,
                       seed: int = 0) -> tuple[Telemetry, dict]:
    """Telemetry of a sweep through ``poses_deg`` with the platform reading ``lag_s`` late."""
    enc = encoders or EncoderModel.paper()
    rng = np.random.default_rng(seed)
    t, path, _, knots = _sweep(poses_deg, limits)
    if enc.gimbal_counts_per_rev:
        # servo tracking: the gimbals reach each pose only within the firmware's dead band (± half a
        # count, different every run), and move linearly between those errors along the sweep
        h = enc.gimbal_step_deg / 2
        err = rng.uniform(-h, h, (len(knots), 2))
        err[0] = 0.0  # starts at the zeroed neutral pose
        path = path + np.column_stack([np.interp(t, knots, err[:, i]) for i in (0, 1)])
    poses = solve_path(ChainModel.from_patient(truth, with_positions=False), path[:, 0], path[:, 1])
    phi = np.array([p.phi_deg for p in poses])
    phi_late = np.interp(t - lag_s, t, phi)  # what the platform encoder reports in the row stamped t
    readings = enc.read(path[:, 0], path[:, 1], phi_late, rng)
    tm = Telemetry(t, readings[:, 0], readings[:, 1], readings[:, 2])
    return tm, {"t_s": t, "psi_deg": path[:, 0], "theta_deg": path[:, 1], "phi_deg": phi,
                "alpha_deg": np.array([p.alpha_deg for p in poses]), "beta_deg": np.array([p.beta_deg for p in poses])}
