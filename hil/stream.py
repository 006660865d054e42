"""The one streaming loop every motion of the rig goes through (``run``, ``acquire``, the
continuous sweep, the soft stop and the return to neutral), in the manner of ruckig's
``update(input, output)``: a :class:`StreamConfig` fixed for the stream (limits, envelope, the
model-consistency check, the session's current limit, which checks run), a plain
:class:`StreamInput` per tick (its setpoint, when, the run-log phase), a :class:`StreamOutput`
(last telemetry, commanded state, tracking error, stop reason) and one :meth:`Stream.update` per
control tick, which

1. waits for the tick (an absolute time, so a stream does not drift, or one period),
2. sends the setpoint (or a heartbeat when there is none),
3. reads the telemetry and writes one run-log row (when a log is kept),
4. runs every check: telemetry age (link), the firmware backing a gimbal off or a latched fault,
   motors enabled, tracking error, the measured position against the rig range, the joint-space
   envelope (:mod:`ankle_ocp.envelope`) on the measured pose, and whether the foot moves as the
   model predicts (:mod:`ankle_ocp.consistency`, every :data:`CONSISTENCY_EVERY_S`, a disagreement
   lasting about a second); the first that trips sets ``out.stop``.

A stop after the foot was seen somewhere it should not be (a measured envelope breach, a model
the foot does not follow, a back-off) sets ``out.breach_t``: the stop path
(:mod:`hil.faultstop`) then stops as quickly as the firmware allows and retraces the path the
foot came by (``out.trail``, the commanded setpoints) instead of taking a new one.

:meth:`Stream.follow` streams a whole trajectory through :meth:`update`, and checks its setpoints
against the envelope once, vectorised, before the first is sent: a setpoint past the envelope is
never sent, the stream stops at the sample before it. Time goes through a clock
(:func:`rig_clock`): the wall clock, the simulated clock of a non-real-time sim rig, or the
emulated board's own time (:class:`hil.emulator_rig.EmulatorClock`: simavr runs slower than real
time on a slow machine, and a host on the wall clock would then stream a plan faster than planned).

A front end that runs the motion in a worker thread (a console) gives the stream
:class:`Controls`: a stop request (a :class:`threading.Event`), checked at every tick that runs
the checks, which raises :class:`OperatorStop` in the loop thread, so that every motion loop
answers it exactly as it answers Ctrl-C (soft stop, park, the log or session closed with the
reason :data:`OPERATOR_STOP`); and a telemetry observer, called with each tick's
:class:`TickRow` in the loop thread.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

import collections
import contextlib
import copy
import gc
from dataclasses import replace

from ankle_ocp.consistency import HOLD_S as CONSISTENCY_HOLD_S, ModelConsistency, YawCheck
from ankle_ocp.envelope import Envelope, Excess, ModelEnvelope
from ankle_ocp.limits import RigLimits
from ankle_ocp.errors import AnkleOcpError
from ankle_ocp.moves import GimbalState, soft_stop as soft_stop_move
from hil.base import BOUNDS_MARGIN_DEG, DEFAULT_CURRENT_LIMIT_A, Rig, RigError, Telemetry, bounds_for

DEFAULT_TRACKING_LIMIT_DEG = 3.0
DEFAULT_TELEMETRY_TIMEOUT_S = 0.3
#: a sample older than the timeout is read again once, up to this long (wall s), before the link
#: counts as lost: a host the OS held has the rig's newer samples unread in its serial buffer
LINK_GRACE_S = 0.05
#: measured angles may exceed the rig range by this much before the stream is stopped
RANGE_MARGIN_DEG = 2.0
#: the model-consistency check runs at most this often (s): its disagreement must last ~1 s
CONSISTENCY_EVERY_S = 0.05
#: the commanded setpoints kept for a retrace after a breach (s of them)
TRAIL_S = 30.0
OVERLOADS = {"overload_psi": "psi", "overload_theta": "theta"}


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


_gc_lock = threading.Lock()
_gc_frozen = 0


@contextlib.contextmanager
def quiet_gc():
    """While the rig moves: every object that exists now is moved out of the cyclic collector's
    reach (:func:`gc.freeze`), so a full collection walks only what the motion itself made. In a
    large process (the console, a test run) a full collection otherwise holds the interpreter for
    100-300 ms, past the firmware's 200 ms communication watchdog. Nests; unfreezes at the end."""
    global _gc_frozen
    with _gc_lock:
        if _gc_frozen == 0:
            gc.freeze()
        _gc_frozen += 1
    try:
        yield
    finally:
        with _gc_lock:
            _gc_frozen -= 1
            if _gc_frozen == 0:
                gc.unfreeze()


def rig_clock(rig: Rig):
    """The clock the host should schedule on: the rig's own (simulated) clock if it has one."""
    return getattr(rig, "clock", None) or WallClock()


@dataclass(frozen=True)
class StreamConfig:
    """What stays the same for a whole stream: the limits and every check."""

    limits: RigLimits
    envelope: Envelope | None = None
    tracking_limit_deg: float | None = DEFAULT_TRACKING_LIMIT_DEG    #: None: not checked
    telemetry_timeout_s: float = DEFAULT_TELEMETRY_TIMEOUT_S
    check_range: bool = True                 #: measured ψ, θ inside the rig range + RANGE_MARGIN_DEG
    checks: bool = True                      #: False for the stop and park moves (rows logged, no stop)
    consistency: ModelConsistency | None = None   #: the platform yaw against the model's chain
    #: each motor's current limit sent with the bounds (A; the firmware backs off above it)
    current_limit_a: tuple[float, float] = (DEFAULT_CURRENT_LIMIT_A, DEFAULT_CURRENT_LIMIT_A)


@dataclass
class StreamInput:
    """What one tick needs: its setpoint, when to send it, what the run log calls it."""

    at: float | None = None                  #: send at this clock time, else after ``wait_s``
    wait_s: float = 0.0
    target: GimbalState | None = None        #: the setpoint; None: heartbeat only
    phase: str = "plan"                      #: run-log phase: approach, plan, stop, park, move, settle
    plan_k: int | None = None
    segment: str = ""


@dataclass
class StreamOutput:
    """What the last tick left: the driver reads it, :meth:`Stream.update` writes it."""

    cmd: GimbalState = field(default_factory=GimbalState)   #: last commanded state
    telemetry: Telemetry | None = None
    tracking_err_deg: float = math.nan
    age_s: float = 0.0
    stop: str | None = None                  #: why the stream must stop (the first check that tripped)
    breach: Excess | None = None             #: the envelope breach, when that was the reason
    peak: Excess | None = None               #: the largest measured envelope excess (how far the foot got)
    peak_setpoint: Excess | None = None      #: the largest excess of the setpoints checked
    lag_s: float = 0.0                       #: largest lateness of a tick against its schedule
    ticks: int = 0
    yaw: YawCheck | None = None              #: the consistency check that stopped the stream
    inconsistent_since: float | None = None  #: clock time the yaw check has disagreed since
    consistency_at: float = -math.inf        #: clock time of the last yaw check
    #: a stop after the foot was seen where it should not be: clock time the trouble began (the
    #: stop then retraces ``trail``, the commanded setpoints, to before it)
    breach_t: float | None = None
    trail: "collections.deque" = field(default_factory=lambda: collections.deque(maxlen=int(TRAIL_S * 100)))
    recent: "collections.deque" = field(default_factory=lambda: collections.deque(maxlen=20))   #: last telemetry


#: the stop reason of a stop asked from outside the loop (the operator's stop on a console)
OPERATOR_STOP = "stopped by operator"


class OperatorStop(KeyboardInterrupt):
    """A stop request seen by the loop: a KeyboardInterrupt, so every motion loop answers it as
    Ctrl-C. ``partial`` is what the motion got done (a driver sets it before it re-raises)."""

    partial = None

    def __str__(self) -> str:
        return OPERATOR_STOP


@dataclass(frozen=True)
class TickRow:
    """One control tick as a front end sees it: the measured and commanded pose, the joint angles
    about the model's axes (only with a model envelope), how far inside the envelope, the faults."""

    t_s: float
    phase: str                               #: approach, plan, move, settle, stop, park
    psi_deg: float
    theta_deg: float
    phi_deg: float
    psi_cmd_deg: float
    theta_cmd_deg: float
    tracking_err_deg: float                  #: nan while the motors are off
    enabled: bool
    fault: int
    fault_names: tuple[str, ...]
    df_deg: float | None = None              #: DF (+) / PF (-) about the model's TTJ, when known
    inv_deg: float | None = None             #: INV (+) / EV (-) about the model's STJ, when known
    envelope_limit: str | None = None        #: the nearest limit: DF, PF, INV, EV, or None (no envelope)
    envelope_inside_deg: float | None = None  #: how far inside that limit (negative: past it)
    stop: str | None = None                  #: why the stream stops, from this tick on
    current_a: tuple[float, float] = (math.nan, math.nan)   #: each motor's current (the firmware's), A
    backoff: bool = False                    #: the firmware is backing a gimbal off


@dataclass(frozen=True)
class Controls:
    """What a front end hands a motion from outside the loop.

    ``stop``: set from any thread; the loop raises :class:`OperatorStop` at the next tick that runs
    the checks (not during the stop and park moves). ``observer(row)``: called with each tick's
    :class:`TickRow` in the loop thread, after the checks; it must return at once (a console puts
    the row into a bounded queue and drops it when the queue is full) and must not raise (an
    exception stops the motion softly, as any error in the loop does)."""

    stop: threading.Event | None = None
    observer: Callable[[TickRow], None] | None = None


NO_CONTROLS = Controls()


class _NoLog:
    """Stands in for the run log when none is kept."""

    def row(self, values: dict) -> None:
        pass

    def comment(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


class Stream:
    """The loop's fixed parts: the rig, its clock, the run log (or none), its time origin and the
    :class:`StreamConfig`."""

    def __init__(self, rig: Rig, config: StreamConfig, clock=None, log=None, dt: float | None = None,
                 controls: Controls | None = None):
        self.rig = rig
        self.config = config
        self.clock = clock or rig_clock(rig)
        self.log = log if log is not None else _NoLog()
        self.t0 = self.clock.now()
        self.dt = dt or config.limits.dt
        self.controls = controls or NO_CONTROLS

    def unchecked(self) -> "Stream":
        """The same stream (rig, log, time origin) for the stop and park moves: no check stops it."""
        other = copy.copy(self)
        other.config = replace(self.config, checks=False)
        return other

    def now(self) -> float:
        """Seconds since the stream's time origin (the run log's ``t_s``)."""
        return self.clock.now() - self.t0

    def _breach(self, out: StreamOutput, ex: Excess, inp: StreamInput) -> None:
        plan_t = f", plan t {inp.plan_k * self.dt:.2f} s" if inp.plan_k is not None and self.dt else ""
        out.breach = ex
        out.stop = ex.line(f"at t = {self.now():.2f} s ({inp.phase}{plan_t})")

    def update(self, inp: StreamInput, out: StreamOutput) -> None:
        """One control tick (see the module docstring); sets ``out.stop`` when a check trips."""
        clock, rig = self.clock, self.rig
        stop = self.controls.stop
        if self.config.checks and stop is not None and stop.is_set():
            raise OperatorStop
        if inp.at is not None:
            clock.sleep_until(inp.at)
            out.lag_s = max(out.lag_s, clock.now() - inp.at)
        elif inp.wait_s > 0:
            clock.sleep(inp.wait_s)
        if inp.target is not None:
            p, th = (float(x) for x in inp.target.position_deg)
            rig.send_setpoint(p, th, self.dt)
            out.cmd = inp.target
            out.trail.append((clock.now(), p, th))
        else:
            rig.heartbeat()
        self.observe(inp, out)

    def observe(self, inp: StreamInput, out: StreamOutput) -> None:
        """Read the telemetry, log one row and run the checks (the second half of a tick)."""
        clock, rig, cfg = self.clock, self.rig, self.config
        tm = rig.telemetry(timeout_s=1.0)
        if getattr(clock, "realtime", False) and clock.now() - tm.host_time_s > cfg.telemetry_timeout_s:
            with contextlib.suppress(RigError):
                tm = rig.next_telemetry(timeout_s=LINK_GRACE_S)
        out.telemetry, out.ticks = tm, out.ticks + 1
        out.recent.append(tm)
        out.age_s = clock.now() - tm.host_time_s
        e_p, e_t = tm.psi_deg - tm.psi_cmd_deg, tm.theta_deg - tm.theta_cmd_deg
        out.tracking_err_deg = math.hypot(e_p, e_t) if tm.enabled else math.nan
        cmd = out.cmd.position_deg
        self.log.row({"t_s": self.now(), "psi_cmd_deg": cmd[0], "theta_cmd_deg": cmd[1],
                      "psi_deg": tm.psi_deg, "theta_deg": tm.theta_deg, "phi_deg": tm.phi_deg, "fault": tm.fault,
                      "phase": inp.phase, "plan_t_s": inp.plan_k * self.dt if inp.plan_k is not None else None,
                      "segment": inp.segment, "psi_fw_cmd_deg": tm.psi_cmd_deg, "theta_fw_cmd_deg": tm.theta_cmd_deg,
                      "duty_psi": tm.duty[0], "duty_theta": tm.duty[1], "tracking_err_deg": out.tracking_err_deg,
                      "enabled": int(tm.enabled), "telemetry_age_s": out.age_s,
                      "current_psi_a": tm.current_a[0], "current_theta_a": tm.current_a[1]})
        ex = None
        if cfg.envelope is not None:         # every tick, stop and park too: the figures
            ex = cfg.envelope.measured([tm.psi_deg], [tm.theta_deg], [tm.phi_deg])
            if out.peak is None or ex.past_deg > out.peak.past_deg:
                out.peak = ex
        if cfg.checks and out.stop is None:
            out.stop = self._check(out, tm)
            if out.stop is None and ex is not None and ex.breached:
                self._breach(out, ex, inp)
                out.breach_t = clock.now()
            if out.stop is None and cfg.consistency is not None:
                out.stop = self._consistent(out, tm)
        if self.controls.observer is not None:
            self.controls.observer(self._row(inp, out, tm, ex))

    def _consistent(self, out: StreamOutput, tm: Telemetry) -> str | None:
        """The yaw check every CONSISTENCY_EVERY_S: a stop once it has disagreed for HOLD_S."""
        now = self.clock.now()
        if now - out.consistency_at < CONSISTENCY_EVERY_S - 1e-9:
            return None
        out.consistency_at = now
        if not tm.enabled:
            out.inconsistent_since = None
            return None
        check = self.config.consistency.check(tm.psi_deg, tm.theta_deg, tm.phi_deg)
        if not check.beyond:
            out.inconsistent_since = None
            return None
        if out.inconsistent_since is None:
            out.inconsistent_since = now
        held = now - out.inconsistent_since
        if held < CONSISTENCY_HOLD_S - 1e-9:
            return None
        out.yaw, out.breach_t = check, out.inconsistent_since
        return (f"the foot does not move as model {self.config.consistency.name} predicts: {check.text()}, "
                f"for {held:.1f} s (at t = {self.now():.2f} s){self._joints(tm)}")

    def _joints(self, tm: Telemetry) -> str:
        """'; DF 2.1, EV 16.6 deg about the model's axes' with a model envelope, else ''."""
        env = self.config.envelope
        if not isinstance(env, ModelEnvelope):
            return ""
        df, inv = (float(x) for x in env.joint_angles([tm.psi_deg], [tm.theta_deg], [tm.phi_deg])[0])
        return (f"; {'DF' if df >= 0 else 'PF'} {abs(df):.1f}, {'INV' if inv >= 0 else 'EV'} {abs(inv):.1f} deg "
                f"about the model's axes")

    def backoff_line(self, out: StreamOutput, tm: Telemetry) -> str:
        """The one line of a back-off: which gimbal, its motor's current, the pose, the joints."""
        recent = list(out.recent) or [tm]
        axis = next((OVERLOADS[n] for n in tm.fault_names if n in OVERLOADS), None)
        peak = [max(t.current_a[i] for t in recent) for i in (0, 1)]
        if axis is None:                     # still backing off: the motor that was over its limit
            axis = "psi" if peak[0] / self.config.current_limit_a[0] >= peak[1] / self.config.current_limit_a[1] \
                else "theta"
        i = 0 if axis == "psi" else 1
        return (f"the firmware backed off the {axis} gimbal: its motor at {peak[i]:.2f} A against the current "
                f"limit {self.config.current_limit_a[i]:.2f} A (the foot or the mechanism resisting), at psi "
                f"{tm.psi_deg:.2f}, theta {tm.theta_deg:.2f} deg (t = {self.now():.2f} s){self._joints(tm)}")

    def _row(self, inp: StreamInput, out: StreamOutput, tm: Telemetry, ex: Excess | None) -> TickRow:
        df = inv = None
        if isinstance(self.config.envelope, ModelEnvelope):
            df, inv = (float(x) for x in self.config.envelope.joint_angles([tm.psi_deg], [tm.theta_deg],
                                                                           [tm.phi_deg])[0])
        known = ex is not None and ex.what != "unreachable"
        cmd = out.cmd.position_deg
        return TickRow(self.now(), inp.phase, tm.psi_deg, tm.theta_deg, tm.phi_deg, float(cmd[0]), float(cmd[1]),
                       out.tracking_err_deg, bool(tm.enabled), int(tm.fault), tuple(tm.fault_names), df, inv,
                       ex.what if ex is not None else None, -ex.past_deg if known else None, out.stop,
                       tuple(tm.current_a), bool(tm.backoff))

    def _check(self, out: StreamOutput, tm: Telemetry) -> str | None:
        cfg = self.config
        if out.age_s > cfg.telemetry_timeout_s:
            return f"link lost: no telemetry for {out.age_s:.2f} s (limit {cfg.telemetry_timeout_s:.2f} s)"
        if tm.backoff or any(n in OVERLOADS for n in tm.fault_names):
            out.breach_t = self.clock.now() - 1.0       # the load rose over the last second or so
            return self.backoff_line(out, tm)
        if tm.fault:
            return f"rig fault latched: {', '.join(tm.fault_names)} (motors cut by the firmware)"
        if not tm.enabled:
            return "the motors were disabled by the rig"
        err, lim = out.tracking_err_deg, cfg.tracking_limit_deg
        if lim is not None and err > lim:
            return (f"tracking error {err:.2f} deg exceeds {lim:g} deg (psi {tm.psi_deg:.2f} vs "
                    f"{tm.psi_cmd_deg:.2f}, theta {tm.theta_deg:.2f} vs {tm.theta_cmd_deg:.2f})")
        if cfg.check_range:
            lo, hi = cfg.limits.lower_deg, cfg.limits.upper_deg
            for i, (name, x) in enumerate((("psi", tm.psi_deg), ("theta", tm.theta_deg))):
                if not lo[i] - RANGE_MARGIN_DEG <= x <= hi[i] + RANGE_MARGIN_DEG:
                    return f"{name} measured at {x:.2f} deg, outside the rig range [{lo[i]:g}, {hi[i]:g}] deg"
        return None

    def check_setpoints(self, out: StreamOutput, pos: np.ndarray) -> Excess | None:
        """The first setpoint of ``pos`` ((n, 2) ψ, θ) past the envelope, or None (figures to
        ``out.peak``). One vectorised call for a whole trajectory or plan."""
        env = self.config.envelope
        if env is None or not self.config.checks or len(pos) == 0:
            return None
        ex = env.setpoints(pos[:, 0], pos[:, 1])
        if ex.what != "unreachable" and (out.peak_setpoint is None or ex.past_deg > out.peak_setpoint.past_deg):
            out.peak_setpoint = ex
        return ex if ex.breached else None

    def _stop_ahead(self, out: StreamOutput, pos, vel, acc, k_breach: int) -> int:
        """How many samples to send before a breach at ``k_breach`` so that the soft stop from the
        last one sent keeps its setpoints inside the ROM itself (the margin is left to the servo's
        error and the measurement): a bisection (a later stop goes further), a heartbeat between
        its steps so that the firmware's watchdog stays fed."""

        def stop_inside(k: int) -> bool:
            self.rig.heartbeat()
            state = out.cmd if k == 0 else GimbalState(pos[k - 1], vel[k - 1], acc[k - 1])
            try:
                stop = soft_stop_move(state, self.config.limits, self.dt)
            except AnkleOcpError:
                return False
            return self.config.envelope.setpoints(stop.pos[:, 0], stop.pos[:, 1]).past_deg <= 0.0

        lo, hi = 0, k_breach                     # stop_inside(lo) is assumed (or nothing better exists)
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if stop_inside(mid):
                lo = mid
            else:
                hi = mid - 1
        return lo

    def follow(self, inp: StreamInput, out: StreamOutput, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray,
               t_begin: float, *, plan_offset: int | None = None, segments: list[str] | None = None,
               each: Callable[[int | None], None] | None = None) -> bool:
        """Stream the samples ``pos`` (with their velocity and acceleration) at ``t_begin + j·dt``,
        one :meth:`update` each, after checking them all against the envelope at once: before a
        breach the stream stops early enough that the soft stop, too, stays inside the envelope
        (the setpoint past it is never sent). ``plan_offset``:
        the samples are plan samples from that index (logged with their plan time and segment).
        ``each(k)`` runs after every tick. With the config's checks, returns False as soon as
        ``out.stop`` is set; without (a stop or park move), streams every sample."""
        dt = self.dt
        checks = self.config.checks
        t_check = self.clock.now()
        breach = self.check_setpoints(out, pos)
        n_ok = len(pos) if breach is None else self._stop_ahead(out, pos, vel, acc, breach.index)
        t_begin += self.clock.now() - t_check      # on the wall clock the check's time delays the start, so
        #                                            the first samples are not sent late in a burst
        for j in range(n_ok):
            k = plan_offset + j if plan_offset is not None else None
            inp.at, inp.plan_k = t_begin + j * dt, k
            inp.segment = segments[k] if segments is not None and k is not None else ""
            inp.target = GimbalState(pos[j].copy(), vel[j].copy(), acc[j].copy())
            self.update(inp, out)
            if each is not None:
                each(k)
            if checks and out.stop is not None:
                return False
        inp.at = None
        if breach is not None and out.stop is None:
            inp.plan_k = plan_offset + n_ok if plan_offset is not None else None
            self._breach(out, breach, inp)
        return out.stop is None


#: how long the start of a motion waits for telemetry showing the motors on after the ENABLE's ACK
ENABLE_WAIT_S = 0.5


def start_motion(rig: Rig, clock, dt: float, zero: bool, poses_deg: np.ndarray,
                 current_limit_a=(DEFAULT_CURRENT_LIMIT_A, DEFAULT_CURRENT_LIMIT_A)) -> Telemetry:
    """The start of every motion: in the homing state clear a stale fault (if possible) and zero
    the encoders at the current (neutral) pose if asked; send the session bounds (the box of
    ``poses_deg`` and the start pose + :data:`hil.base.BOUNDS_MARGIN_DEG`) with each motor's
    current limit; enable. Returns the first telemetry that shows the motors on (or a fault; or the
    latest after :data:`ENABLE_WAIT_S`, which the caller's checks then stop on)."""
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
    # the firmware enables only inside this session's bounds
    rig.set_bounds(*bounds_for(np.vstack([np.asarray(poses_deg, float)[:, :2], [here0]]), BOUNDS_MARGIN_DEG,
                               clip=getattr(rig.info, "limit_deg", None)), current_limit_a=current_limit_a)
    rig.enable()
    # the ENABLE's ACK can overtake the telemetry: wait for a frame that shows the motors on (or a fault)
    t_end = clock.now() + ENABLE_WAIT_S
    clock.sleep(2 * dt)
    while True:
        rig.heartbeat()
        tm = rig.telemetry()
        if tm.enabled or tm.fault or clock.now() >= t_end:
            return tm
        clock.sleep(dt)
