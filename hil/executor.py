"""Run a plan on a rig: ``run_plan(rig, plan, limits, log_path)`` → :class:`RunReport`.

Sequence (any :class:`~hil.base.Rig`: sim, emulator, serial), every tick through the one streaming
loop (:mod:`hil.stream`):

1. handshake (``with rig:`` connects if needed; leaving the block disables, or e-stops after an
   exception, and closes the link), then :func:`hil.stream.start_motion` (homing state: clear a
   stale fault, zero; session bounds from the plan's gimbal box; enable);
2. a ruckig jerk-limited move (:func:`ankle_ocp.moves.move_to`) from where the gimbals are to the
   plan's first sample;
3. stream the plan, one setpoint per control period, scheduled on absolute times
   ``t0 + k·dt`` (no drift), each ramped by the firmware over one period;
4. every period: log a row (:mod:`ankle_ocp.formats.runlog`, each motor's current included) and
   run the stream's checks (tracking error, default limit 3°; the measured position against the
   rig range; the firmware backing a gimbal off at its current limit; latched faults; motors
   enabled; telemetry age) and, with an ``envelope`` (:mod:`ankle_ocp.envelope`), the joint-space
   ROM on every setpoint (the approach and the plan checked before they are streamed) and on
   every measured pose, and with a ``consistency`` check (:mod:`ankle_ocp.consistency`) whether
   the foot moves as the model predicts;
5. on any of these, a refused setpoint, Ctrl-C, SIGTERM/SIGHUP, a full disk or any other exception:
   :func:`hil.faultstop.stop_and_park` (soft stop, then slowly back to neutral when the rig is
   healthy, both logged), then :class:`RunAborted` (a RigError: exit 3) with the reason, or the
   KeyboardInterrupt again (exit 130).

At the end: RMS and peak tracking error, the envelope used and how close the foot came to it, and
the off-axis error of the motion the encoders saw (:func:`ankle_ocp.formats.runlog.off_axis`) when
a model is given. The summary is appended to the log as comments and printed through ``echo``.
``log_path=None`` keeps no run log (``acquire --continuous`` streams its sweep through here and
records the telemetry in its session instead).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ankle_ocp.envelope import Envelope, Excess
from ankle_ocp.errors import BadInput
from ankle_ocp.faults import fault_names
from ankle_ocp.formats.runlog import RunLogWriter, current_limit_comment, off_axis, tracking_stats
from ankle_ocp.moves import GimbalState, move_to
from ankle_ocp.consistency import ModelConsistency
from hil.base import Rig, RigError, Telemetry, limit_ma
from hil.faultstop import rig_error_reason, stop_and_park, stop_reason as fault_reason, stop_signals
from hil.stream import (DEFAULT_TELEMETRY_TIMEOUT_S, DEFAULT_TRACKING_LIMIT_DEG, Controls, OperatorStop, Stream,
                        StreamConfig, StreamInput, StreamOutput, quiet_gc, rig_clock, start_motion)


class RunAborted(RigError):
    """The run was stopped early (soft stop done, motors off); ``report`` has what happened,
    ``reason`` why (the first check that tripped, the rig's error)."""

    def __init__(self, message: str, report: "RunReport | None" = None, reason: str | None = None):
        super().__init__(message)
        self.report = report
        self.reason = reason if reason is not None else (report.stop_reason if report is not None else None)


@dataclass
class RunReport:
    log_path: str | None
    backend: str
    completed: bool
    stop_reason: str | None
    n_plan_samples: int
    n_streamed: int                 #: plan samples sent
    plan_duration_s: float
    run_time_s: float               #: from the first setpoint of the approach to the end of the stop
    rms_tracking_deg: float
    peak_tracking_deg: float
    rms_tracking_axes_deg: tuple[float, float]
    fault: int = 0
    fault_names: tuple[str, ...] = ()
    interrupted: bool = False
    off_axis: dict = field(default_factory=dict)           #: measured, per segment kind
    plan_off_axis: dict = field(default_factory=dict)      #: the plan's own (commanded) motion
    max_schedule_lag_s: float = 0.0
    envelope: str = ""                      #: which joint-space envelope was used ("" = none)
    envelope_peak: dict = field(default_factory=dict)  #: the largest measured excess (how far the foot got)
    after_stop: str = ""                    #: what became of the rig after a stop
    current_limit_a: tuple[float, float] = (0.0, 0.0)   #: each motor's limit this session
    peak_current_a: tuple[float, float] = (0.0, 0.0)    #: the highest each motor's current reached
    consistency: str = ""                   #: the model-consistency check used ("" = none)

    def to_dict(self) -> dict:
        return asdict(self)

    def summary_lines(self) -> list[str]:
        state = "completed" if self.completed else f"stopped: {self.stop_reason}"
        lines = [f"run {state} ({self.n_streamed}/{self.n_plan_samples} plan samples, "
                 f"{self.run_time_s:.1f} s on {self.backend})",
                 f"tracking error: RMS {self.rms_tracking_deg:.3f} deg, peak {self.peak_tracking_deg:.3f} deg "
                 f"(psi RMS {self.rms_tracking_axes_deg[0]:.3f}, theta RMS {self.rms_tracking_axes_deg[1]:.3f})"]
        for kind, d in self.off_axis.items():
            ref = self.plan_off_axis.get(kind)
            plan_txt = f"; plan {ref['rms_off_axis_deg']:.3f}" if ref else ""
            lo, hi = d["about_axis_range_deg"]
            lines.append(f"off-axis {kind} (rotation not about {d['axis']}): RMS {d['rms_off_axis_deg']:.3f} deg, "
                         f"peak {d['peak_off_axis_deg']:.3f} deg over {d['n']} samples, "
                         f"about {d['axis']} {lo:.1f}..{hi:.1f} deg{plan_txt}")
        lines.append(f"joint-space envelope: {self.envelope or 'none'}")
        pk = self.envelope_peak
        if pk:
            where = (f"{pk['past_deg']:.2f} deg past" if pk["past_deg"] > 0 else f"{-pk['past_deg']:.2f} deg inside")
            lines.append(f"closest to the envelope (measured): {pk['what']} {pk['value_deg']:.2f} deg, "
                         f"{where} its limit {pk['limit_deg']:.2f} deg (margin {pk['margin_deg']:.2f} deg)")
        lim, pk = self.current_limit_a, self.peak_current_a
        lines.append(f"motor current: peak psi {pk[0]:.2f} A, theta {pk[1]:.2f} A (current limit {lim[0]:.2f} / "
                     f"{lim[1]:.2f} A)")
        if self.consistency:
            lines.append(f"model consistency: {self.consistency}")
        if self.after_stop:
            lines.append(f"after the stop: {self.after_stop}")
        if self.fault:
            lines.append(f"faults latched: {', '.join(self.fault_names)}")
        if self.log_path is not None:
            lines.append(f"log: {self.log_path}")
        return lines


def _plan_arrays(plan) -> tuple[np.ndarray, list[str], float, np.ndarray]:
    """(n, 2) ψ, θ; segment labels; dt; plan φ — of a :class:`~ankle_ocp.formats.plan.Plan`."""
    if not hasattr(plan, "gimbal"):
        raise TypeError("plan must be an ankle_ocp.formats.plan.Plan")
    g = np.asarray(plan.gimbal, float)
    return g[:, :2], list(plan.segment), float(plan.dt), g[:, 2]


def _derivatives(g: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Backward-difference velocity and acceleration of a sampled path (rest before the start)."""
    pad = np.vstack([g[:1], g[:1], g])
    v = np.diff(pad, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    return v[1:], a


def check_plan_fits_rig(g: np.ndarray, dt: float, info, source: str = "plan") -> None:
    """The plan must fit the firmware's own limits (it would refuse the setpoints otherwise)."""
    if info is None:
        return
    for i, name in enumerate(("psi_deg", "theta_deg")):
        lo, hi = info.limit_deg[i]
        col = g[:, i]
        k = int(np.argmax(np.maximum(col - hi, lo - col)))
        if col[k] > hi or col[k] < lo:
            raise BadInput(f"{col[k]:g} deg is outside the rig firmware's limits [{lo:g}, {hi:g}] deg",
                           file=source, where=f"sample {k}, column {name}")
        v = np.abs(np.diff(col)) / dt
        if v.size and v.max() > info.max_velocity_dps[i] * 0.98:
            k = int(np.argmax(v))
            raise BadInput(f"{v[k]:.1f} deg/s exceeds the rig firmware's velocity limit "
                           f"{info.max_velocity_dps[i]:g} deg/s", file=source, where=f"sample {k + 1}, column {name}")




def limit_comment(config: StreamConfig) -> str:
    """The run log's / session's comment naming this session's current limits."""
    return current_limit_comment(config.current_limit_a)


def excess_dict(ex: Excess | None) -> dict:
    """An envelope excess as plain numbers (the report, the figures in the tests)."""
    if ex is None:
        return {}
    return {"what": ex.what, "value_deg": ex.value_deg, "limit_deg": ex.limit_deg, "past_deg": ex.past_deg,
            "margin_deg": ex.margin_deg, "measured": ex.measured}


@dataclass
class _RunStats:
    """What the run collects per tick for its report."""

    errs: list = field(default_factory=list)
    err_axes: list = field(default_factory=list)
    meas_rows: list = field(default_factory=list)   # plan phase: (segment, psi, theta, phi)
    streamed: int = 0
    peak_current: list = field(default_factory=lambda: [0.0, 0.0])

    def collect(self, out: StreamOutput, k: int | None, segments: list[str]) -> None:
        tm = out.telemetry
        self.peak_current = [max(p, c) for p, c in zip(self.peak_current, tm.current_a)]
        if tm.enabled:
            self.errs.append(out.tracking_err_deg)
            self.err_axes.append((tm.psi_deg - tm.psi_cmd_deg, tm.theta_deg - tm.theta_cmd_deg))
        if k is not None:
            self.streamed = k + 1
            self.meas_rows.append((segments[k], tm.psi_deg, tm.theta_deg, tm.phi_deg))


def _stream_plan(stream: Stream, inp: StreamInput, out: StreamOutput, g: np.ndarray, segments: list[str],
                 stats: _RunStats, on_sample, progress) -> bool:
    """From where the gimbals are, jerk-limited to the plan's start (``approach``), then the plan
    itself (``plan``), one tick per sample. Returns False on a stop (``out.stop``)."""
    dt, n = stream.dt, len(g)
    tm = out.telemetry
    here = GimbalState.at_rest([tm.psi_deg, tm.theta_deg])
    out.cmd = here
    t_next = stream.clock.now() + dt

    def each(k: int | None) -> None:
        stats.collect(out, k, segments)
        if out.stop is None:
            if on_sample is not None:
                on_sample(k if k is not None else -1, out.telemetry)
            if progress is not None and k is not None:
                progress(k * dt, (n - 1) * dt)

    inp.phase = "approach"
    if np.max(np.abs(here.position_deg - g[0])) > 1e-3:
        mv = move_to(here, GimbalState.at_rest(g[0]), stream.config.limits, dt)
        if not stream.follow(inp, out, mv.pos[1:], mv.vel[1:], mv.acc[1:], t_next, each=each):
            return False
        t_next += (len(mv.pos) - 1) * dt
    inp.phase = "plan"
    v, a = _derivatives(g, dt)
    return stream.follow(inp, out, g, v, a, t_next, plan_offset=0, segments=segments, each=each)


def _report(stats: _RunStats, out: StreamOutput, *, log_path, backend: str, stop_reason: str | None, n: int,
            dt: float, run_time_s: float, interrupted: bool, envelope: Envelope | None, after_stop: str,
            model, g: np.ndarray, plan_phi: np.ndarray, config: StreamConfig) -> RunReport:
    rms, peak = tracking_stats(np.array(stats.errs, float))
    ea = np.array(stats.err_axes, float).reshape(-1, 2)
    rms_axes = tuple(float(np.sqrt(np.mean(ea[:, i] ** 2))) if len(ea) else math.nan for i in range(2))
    fault = out.telemetry.fault if out.telemetry is not None else 0
    report = RunReport(
        log_path=None if log_path is None else str(log_path), backend=backend, completed=stop_reason is None,
        stop_reason=stop_reason, n_plan_samples=n, n_streamed=stats.streamed, plan_duration_s=(n - 1) * dt,
        run_time_s=run_time_s, rms_tracking_deg=rms, peak_tracking_deg=peak, rms_tracking_axes_deg=rms_axes,
        fault=fault, fault_names=fault_names(fault), interrupted=interrupted, max_schedule_lag_s=out.lag_s,
        envelope=envelope.describe() if envelope is not None else "", envelope_peak=excess_dict(out.peak),
        after_stop=after_stop, current_limit_a=tuple(config.current_limit_a),
        peak_current_a=tuple(stats.peak_current),
        consistency=config.consistency.describe() if config.consistency is not None else "")
    if model is not None and stats.meas_rows:
        T, S = model.ttj_axis_rig(), model.stj_axis_rig()
        segs = [r[0] for r in stats.meas_rows]
        m = np.array([r[1:] for r in stats.meas_rows], float)
        report.off_axis = off_axis(segs, m[:, 0], m[:, 1], m[:, 2], T, S)
        kk = np.arange(len(stats.meas_rows))
        report.plan_off_axis = off_axis(segs, g[kk, 0], g[kk, 1], plan_phi[kk], T, S)
    return report


def run_plan(rig: Rig, plan, limits, log_path: str | Path | None, *, model=None, envelope: Envelope | None = None,
             tracking_limit_deg: float = DEFAULT_TRACKING_LIMIT_DEG,
             telemetry_timeout_s: float = DEFAULT_TELEMETRY_TIMEOUT_S, zero: bool = True,
             comments: list[str] | None = None, on_sample: Callable[[int, Telemetry], None] | None = None,
             progress: Callable[[float, float], None] | None = None,
             echo: Callable[[str], None] | None = print, plan_source: str = "plan",
             controls: Controls | None = None, consistency: ModelConsistency | None = None,
             current_limit_a: Sequence[float] | float | None = None) -> RunReport:
    """Execute ``plan`` on ``rig`` (see module docstring). ``model`` (PatientModel) enables the
    off-axis report; ``envelope`` the joint-space ROM check on every setpoint and measured pose;
    ``on_sample(k, telemetry)`` is called every period (tests may raise from it);
    ``progress(t_done_s, t_total_s)`` for a progress bar; ``controls`` a stop request and a
    telemetry observer (:class:`hil.stream.Controls`); ``consistency`` the check that the foot
    moves as the model predicts; ``current_limit_a`` each motor's limit sent with the bounds
    (default :data:`hil.base.DEFAULT_CURRENT_LIMIT_A`). Raises :class:`RunAborted` (exit 3) after
    a soft stop, or re-raises KeyboardInterrupt (an :class:`~hil.stream.OperatorStop` with the
    report as its ``partial``) after a soft stop."""
    g, segments, dt, plan_phi = _plan_arrays(plan)
    n = len(g)
    if abs(dt - limits.dt) > 1e-6 * limits.dt + 1e-9:
        raise BadInput(f"sampled at {1 / dt:g} Hz, the rig runs at {limits.control_rate_hz:g} Hz",
                       file=plan_source, where="column t_s")
    clock = rig_clock(rig)
    cfg = StreamConfig(limits, envelope, tracking_limit_deg, telemetry_timeout_s, consistency=consistency,
                       current_limit_a=tuple(x / 1000.0 for x in limit_ma(current_limit_a)))
    inp = StreamInput()
    out, stats = StreamOutput(), _RunStats()
    stop_reason: str | None = None
    interrupted, cause, after_stop = False, None, ""

    with stop_signals(), quiet_gc(), rig:
        info = rig.info
        backend = getattr(info, "backend", "") or type(rig).__name__
        check_plan_fits_rig(g, dt, info, plan_source)
        head = [f"ankle-ocp run log; plan {plan_source}; rig {backend}; firmware "
                f"{getattr(info, 'firmware_version', '?')}; dt {dt:g} s"] + list(comments or [])
        head.append(f"envelope: {envelope.describe() if envelope is not None else 'none'}")
        head.append(limit_comment(cfg))
        if consistency is not None:
            head.append(f"model consistency: {consistency.describe()}")
        log = RunLogWriter(log_path, head) if log_path is not None else None
        stream = Stream(rig, cfg, clock, log, dt, controls)
        t_start = clock.now()
        try:
            try:
                if progress is not None:    # the front end's first report (a display to start) while the motors are off
                    progress(0.0, (n - 1) * dt)
                out.telemetry = start_motion(rig, clock, dt, zero, g, cfg.current_limit_a)
                t_start = clock.now()
                if not _stream_plan(stream, inp, out, g, segments, stats, on_sample, progress):
                    stop_reason = out.stop
            except RigError as exc:
                stop_reason = rig_error_reason(stream, inp, out, exc)
            except (KeyboardInterrupt, Exception) as exc:   # Ctrl-C, SIGTERM/SIGHUP, disk full, a bug: hil.faultstop
                interrupted, cause, stop_reason = isinstance(exc, KeyboardInterrupt), exc, fault_reason(exc)
            if stop_reason is not None:
                after_stop = stop_and_park(stream, inp, out)
            try:
                rig.disable()
            except RigError:
                if stop_reason is None:
                    raise
        finally:
            report = _report(stats, out, log_path=log_path, backend=backend, stop_reason=stop_reason, n=n, dt=dt,
                             run_time_s=clock.now() - t_start, interrupted=interrupted, envelope=envelope,
                             after_stop=after_stop, model=model, g=g, plan_phi=plan_phi, config=cfg)
            for line in report.summary_lines():
                stream.log.comment(line)
            stream.log.close()
            if echo is not None:
                for line in report.summary_lines():
                    echo(line)

    if interrupted:
        if isinstance(cause, OperatorStop):
            cause.partial = report
        raise cause
    if stop_reason is not None:
        raise RunAborted(stop_message(report), report)
    return report


def stop_message(report: RunReport) -> str:
    """The one line saying how far a stopped run got, why, and what became of the rig."""
    parked = "back at neutral" if report.after_stop.endswith("back to neutral") else "not back at neutral"
    return (f"run stopped after {report.n_streamed}/{report.n_plan_samples} plan samples: {report.stop_reason}; "
            f"soft stop done, {parked}, motors disabled" + (f" (log: {report.log_path})" if report.log_path else ""))
