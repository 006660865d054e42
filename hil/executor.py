"""Run a plan on a rig: ``run_plan(rig, plan, limits, log_path)`` → :class:`RunReport`.

Sequence (any :class:`~hil.base.Rig`: sim, emulator, serial):

1. handshake (``with rig:`` connects if needed; leaving the block disables, or e-stops after an
   exception, and closes the link), in the homing state: clear a stale fault if possible, zero the
   encoders at the current (neutral) pose if asked; send the session bounds (the plan's gimbal box
   and the start pose, + :data:`hil.base.BOUNDS_MARGIN_DEG`), enable;
2. a ruckig jerk-limited move (:func:`ankle_ocp.moves.move_to`) from where the gimbals are to the
   plan's first sample;
3. stream the plan, one setpoint per control period, scheduled on absolute times
   ``t0 + k·dt`` (no drift), each ramped by the firmware over one period;
4. every period: log a row (:mod:`ankle_ocp.formats.runlog`) and watch tracking error (default limit 3°), the
   measured position against the rig range, latched faults, motors still enabled, refused
   setpoints and telemetry age (link health);
5. on any of these, or Ctrl-C (KeyboardInterrupt): a soft stop — jerk-limited to rest from the
   current *commanded* state (:func:`ankle_ocp.moves.soft_stop`) — unless the firmware already
   cut the motors, then disable; raise :class:`RunAborted` (a RigError: exit 3) with the reason, or
   re-raise the KeyboardInterrupt (exit 130). A second Ctrl-C during the stop e-stops at once.
   SIGTERM/SIGHUP, a full disk (the run log's :class:`~ankle_ocp.errors.RecordingFailed`) and any
   other exception in the loop take the same soft stop (:mod:`hil.faultstop`), then the rig goes
   back to neutral (the rig itself is fine) before the exception or RunAborted is raised.

At the end: RMS and peak tracking error, and the off-axis error of the motion the encoders saw
(:func:`ankle_ocp.formats.runlog.off_axis`) when a model is given. The summary is appended to the log as
comments and printed through ``echo``. ``log_path=None`` keeps no run log (``acquire --continuous``
streams its sweep through here and records the telemetry in its session instead).

Time goes through a clock (:func:`rig_clock`): the wall clock for real-time back-ends, or the
simulated clock of a non-real-time :class:`~hil.sim_rig.SimRig`, so the same code runs faster than
real time in tests.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ankle_ocp.errors import BadInput, SolverFailure
from ankle_ocp.faults import fault_names
from ankle_ocp.formats.runlog import RunLogWriter, off_axis, tracking_stats
from ankle_ocp.moves import GimbalState, move_to, soft_stop
from hil.base import BOUNDS_MARGIN_DEG, Rig, RigError, Telemetry, bounds_for
from hil.faultstop import host_side, park, stop_reason as fault_reason, stop_signals

DEFAULT_TRACKING_LIMIT_DEG = 3.0
DEFAULT_TELEMETRY_TIMEOUT_S = 0.3
#: measured angles may exceed the plan's rig range by this much before the run is stopped
RANGE_MARGIN_DEG = 2.0


class WallClock:
    """Real time (time.monotonic)."""

    realtime = True

    @staticmethod
    def now() -> float:
        return time.monotonic()

    @staticmethod
    def sleep_until(t: float) -> None:
        d = t - time.monotonic()
        if d > 0:
            time.sleep(d)

    @staticmethod
    def sleep(dt: float) -> None:
        if dt > 0:
            time.sleep(dt)


def rig_clock(rig: Rig):
    """The clock the host should schedule on: the rig's own (simulated) clock if it has one."""
    return getattr(rig, "clock", None) or WallClock()


class RunAborted(RigError):
    """The run was stopped early (soft stop done, motors off); ``report`` has what happened."""

    def __init__(self, message: str, report: "RunReport | None" = None):
        super().__init__(message)
        self.report = report


class _NoLog:
    """Stands in for the run log when none is kept."""

    def row(self, values: dict) -> None:
        pass

    def comment(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


class _Stop(Exception):
    """Internal: a watched condition tripped."""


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


def run_plan(rig: Rig, plan, limits, log_path: str | Path | None, *, model=None,
             tracking_limit_deg: float = DEFAULT_TRACKING_LIMIT_DEG,
             telemetry_timeout_s: float = DEFAULT_TELEMETRY_TIMEOUT_S, zero: bool = True,
             comments: list[str] | None = None, on_sample: Callable[[int, Telemetry], None] | None = None,
             progress: Callable[[float, float], None] | None = None,
             echo: Callable[[str], None] | None = print, plan_source: str = "plan") -> RunReport:
    """Execute ``plan`` on ``rig`` (see module docstring). ``model`` (PatientModel) enables the
    off-axis report; ``on_sample(k, telemetry)`` is called every period (tests may raise from it);
    ``progress(t_done_s, t_total_s)`` for a progress bar. Raises :class:`RunAborted` (exit 3) after
    a soft stop, or re-raises KeyboardInterrupt after a soft stop."""
    g, segments, dt, plan_phi = _plan_arrays(plan)
    n = len(g)
    if abs(dt - limits.dt) > 1e-6 * limits.dt + 1e-9:
        raise BadInput(f"sampled at {1 / dt:g} Hz, the rig runs at {limits.control_rate_hz:g} Hz",
                       file=plan_source, where="column t_s")
    clock = rig_clock(rig)
    lo = limits.lower_deg - RANGE_MARGIN_DEG
    hi = limits.upper_deg + RANGE_MARGIN_DEG
    v_plan, a_plan = _derivatives(g, dt)

    errs: list[float] = []
    err_axes: list[tuple[float, float]] = []
    meas_rows: list[tuple[str, float, float, float]] = []   # plan-phase (segment, psi, theta, phi)
    state = {"phase": "approach", "cmd": GimbalState(), "k": -1, "streamed": 0, "lag": 0.0}
    stop_reason: str | None = None
    interrupted = False
    cause: BaseException | None = None
    last_tm: Telemetry | None = None
    t_log0 = clock.now()

    with stop_signals(), rig:
        info = rig.info
        backend = getattr(info, "backend", "") or type(rig).__name__
        check_plan_fits_rig(g, dt, info, plan_source)
        head = [f"ankle-ocp run log; plan {plan_source}; rig {backend}; firmware "
                f"{getattr(info, 'firmware_version', '?')}; dt {dt:g} s"] + list(comments or [])
        log = RunLogWriter(log_path, head) if log_path is not None else _NoLog()
        t_log0 = clock.now()
        t_start = t_log0

        def observe(psi_cmd: float, theta_cmd: float, plan_k: int | None) -> Telemetry:
            """Log one row and check the watched conditions (raises _Stop)."""
            nonlocal last_tm
            tm = rig.telemetry(timeout_s=1.0)
            last_tm = tm
            now = clock.now()
            age = now - tm.host_time_s
            e_p, e_t = tm.psi_deg - tm.psi_cmd_deg, tm.theta_deg - tm.theta_cmd_deg
            err = math.hypot(e_p, e_t) if tm.enabled else math.nan
            seg = segments[plan_k] if plan_k is not None else ""
            log.row({"t_s": now - t_log0, "psi_cmd_deg": psi_cmd, "theta_cmd_deg": theta_cmd,
                     "psi_deg": tm.psi_deg, "theta_deg": tm.theta_deg, "phi_deg": tm.phi_deg, "fault": tm.fault,
                     "phase": state["phase"], "plan_t_s": plan_k * dt if plan_k is not None else None,
                     "segment": seg, "psi_fw_cmd_deg": tm.psi_cmd_deg, "theta_fw_cmd_deg": tm.theta_cmd_deg,
                     "duty_psi": tm.duty[0], "duty_theta": tm.duty[1], "tracking_err_deg": err,
                     "enabled": int(tm.enabled), "telemetry_age_s": age})
            if state["phase"] != "stop":
                if tm.enabled:
                    errs.append(err)
                    err_axes.append((e_p, e_t))
                if plan_k is not None:
                    meas_rows.append((seg, tm.psi_deg, tm.theta_deg, tm.phi_deg))
            if age > telemetry_timeout_s:
                raise _Stop(f"link lost: no telemetry for {age:.2f} s (limit {telemetry_timeout_s:.2f} s)")
            if tm.fault:
                raise _Stop(f"rig fault latched: {', '.join(tm.fault_names)} (motors cut by the firmware)")
            if not tm.enabled:
                raise _Stop("the motors were disabled by the rig")
            if err > tracking_limit_deg:
                raise _Stop(f"tracking error {err:.2f} deg exceeds {tracking_limit_deg:g} deg "
                            f"(psi {tm.psi_deg:.2f} vs {tm.psi_cmd_deg:.2f}, theta {tm.theta_deg:.2f} vs "
                            f"{tm.theta_cmd_deg:.2f})")
            for i, (name, x) in enumerate((("psi", tm.psi_deg), ("theta", tm.theta_deg))):
                if not lo[i] <= x <= hi[i]:
                    raise _Stop(f"{name} measured at {x:.2f} deg, outside the rig range "
                                f"[{limits.lower_deg[i]:g}, {limits.upper_deg[i]:g}] deg")
            return tm

        def stream(points: np.ndarray, vel: np.ndarray, acc: np.ndarray, plan_offset: int | None,
                   t_begin: float) -> float:
            """Send ``points`` at t_begin + (j+1)·dt ... returns the time of the last one."""
            for j in range(len(points)):
                t_j = t_begin + j * dt
                clock.sleep_until(t_j)
                state["lag"] = max(state["lag"], clock.now() - t_j)
                p, th = float(points[j, 0]), float(points[j, 1])
                k = plan_offset + j if plan_offset is not None else None
                rig.send_setpoint(p, th, dt)
                state["cmd"] = GimbalState(points[j].copy(), vel[j].copy(), acc[j].copy())
                if k is not None:
                    state["k"] = k
                    state["streamed"] = k + 1
                tm = observe(p, th, k)
                if on_sample is not None:
                    on_sample(k if k is not None else -1, tm)
                if progress is not None and k is not None:
                    progress(k * dt, (n - 1) * dt)
            return t_begin + (len(points) - 1) * dt

        try:
            try:
                tm0 = rig.telemetry()
                if tm0.fault or zero:
                    rig.disable()
                    with rig.homing():                 # ZERO / CLEAR_FAULT only in the homing state
                        if tm0.fault:
                            try:
                                rig.clear_fault()
                            except RigError as exc:
                                raise RigError(f"a fault is latched on the rig ({', '.join(tm0.fault_names)}) "
                                               f"and could not be cleared: {exc}") from None
                        if zero:
                            rig.zero()
                here0 = (0.0, 0.0) if zero else (tm0.psi_deg, tm0.theta_deg)
                # the firmware enables only inside this session's bounds: the plan's box (+ start)
                rig.set_bounds(*bounds_for(np.vstack([g, [here0]]), BOUNDS_MARGIN_DEG,
                                           clip=getattr(info, "limit_deg", None)))
                rig.enable()
                clock.sleep(2 * dt)                    # let telemetry catch up with the enable
                rig.heartbeat()
                tm = rig.telemetry()
                here = GimbalState.at_rest([tm.psi_deg, tm.theta_deg])
                state["cmd"] = here
                t_start = clock.now()
                t_next = t_start + dt
                if np.max(np.abs(here.position_deg - g[0])) > 1e-3:
                    mv = move_to(here, GimbalState.at_rest(g[0]), limits, dt)
                    t_last = stream(mv.pos[1:], mv.vel[1:], mv.acc[1:], None, t_next)
                    t_next = t_last + dt
                state["phase"] = "plan"
                stream(g, v_plan, a_plan, 0, t_next)
            except _Stop as exc:
                stop_reason = str(exc)
            except RigError as exc:
                stop_reason = str(exc)
                try:                                   # a NACK may arrive before the fault's telemetry
                    tm = rig.next_telemetry(timeout_s=0.1)
                    if tm.fault and "faults:" not in stop_reason:
                        stop_reason += f" (faults: {', '.join(tm.fault_names)})"
                    state["phase"] = "stop"
                    observe(*state["cmd"].position_deg, None)     # log the state at the stop
                except (_Stop, RigError):
                    pass
            except (KeyboardInterrupt, Exception) as exc:   # Ctrl-C, SIGTERM/SIGHUP, disk full, a bug: hil.faultstop
                interrupted, cause, stop_reason = isinstance(exc, KeyboardInterrupt), exc, fault_reason(exc)

            if stop_reason is not None:
                state["phase"] = "stop"
                soft_stop_rig(rig, clock, state["cmd"], limits, dt, observe, last_tm)
                if host_side(cause):
                    park(rig, clock, limits, dt)
            try:
                rig.disable()
            except RigError:
                if stop_reason is None:
                    raise
        finally:
            t_end = clock.now()
            errs_a = np.array(errs, float)
            rms, peak = tracking_stats(errs_a)
            ea = np.array(err_axes, float).reshape(-1, 2)
            rms_axes = tuple(float(np.sqrt(np.mean(ea[:, i] ** 2))) if len(ea) else math.nan for i in range(2))
            fault = last_tm.fault if last_tm is not None else 0
            report = RunReport(
                log_path=None if log_path is None else str(log_path), backend=backend, completed=stop_reason is None,
                stop_reason=stop_reason, n_plan_samples=n, n_streamed=state["streamed"],
                plan_duration_s=(n - 1) * dt, run_time_s=t_end - t_start, rms_tracking_deg=rms,
                peak_tracking_deg=peak, rms_tracking_axes_deg=rms_axes, fault=fault,
                fault_names=fault_names(fault), interrupted=interrupted,
                max_schedule_lag_s=state["lag"])
            if model is not None:
                T, S = model.ttj_axis_rig(), model.stj_axis_rig()
                if meas_rows:
                    segs = [r[0] for r in meas_rows]
                    m = np.array([r[1:] for r in meas_rows], float)
                    report.off_axis = off_axis(segs, m[:, 0], m[:, 1], m[:, 2], T, S)
                    kk = np.arange(len(meas_rows))
                    report.plan_off_axis = off_axis(segs, g[kk, 0], g[kk, 1], plan_phi[kk], T, S)
            for line in report.summary_lines():
                log.comment(line)
            log.close()
            if echo is not None:
                for line in report.summary_lines():
                    echo(line)

    if interrupted:
        raise cause
    if stop_reason is not None:
        raise RunAborted(f"run stopped after {report.n_streamed}/{n} plan samples: {stop_reason}; "
                         f"soft stop done, motors disabled" + (f" (log: {log_path})" if log_path else ""), report)
    return report


def soft_stop_rig(rig: Rig, clock, cmd, limits, dt: float, observe=None, last_tm: Telemetry | None = None) -> None:
    """Jerk-limited stop from the commanded state ``cmd`` (GimbalState), then hold briefly.

    Skipped when the firmware already cut the motors (fault latched or disabled) or the link is
    down; a rig error during the stop e-stops; a second Ctrl-C e-stops and propagates."""
    tm = last_tm
    try:
        tm = rig.telemetry(timeout_s=0.2)
    except RigError:
        pass
    if tm is not None and (tm.fault or not tm.enabled):
        return                                     # the firmware already cut the motors
    if not getattr(rig, "link_up", True):
        return
    try:
        traj = soft_stop(cmd, limits, dt)
        t0 = clock.now()
        for j in range(1, len(traj.pos)):
            clock.sleep_until(t0 + (j - 1) * dt)
            p, th = float(traj.pos[j, 0]), float(traj.pos[j, 1])
            rig.send_setpoint(p, th, dt)
            if observe is not None:
                try:
                    observe(p, th, None)
                except _Stop:
                    pass
        p, th = float(traj.pos[-1, 0]), float(traj.pos[-1, 1])
        for _ in range(int(round(0.2 / dt))):    # hold at the stop while the servo settles (logged)
            clock.sleep(dt)
            rig.heartbeat()
            if observe is not None:
                try:
                    observe(p, th, None)
                except _Stop:
                    pass
    except KeyboardInterrupt:
        rig.estop()
        raise
    except (RigError, SolverFailure):
        try:
            rig.estop()
        except RigError:
            pass
