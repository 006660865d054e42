"""The one path every stop takes while the rig moves (``run``, ``acquire``, the continuous sweep).

* :func:`stop_signals`: while the rig moves, SIGTERM and SIGHUP raise
  :class:`~ankle_ocp.errors.Terminated` (a KeyboardInterrupt) in the main thread, so a ``kill`` or
  a closed terminal is handled like Ctrl-C: soft stop, rows kept, a summary, one line.
* :func:`stop_reason`: the one-line reason for any exception caught in a motion loop (an I/O
  error such as a full disk, a bug, the operator's stop request), so the loop soft-stops instead
  of e-stopping.
* :func:`stop_and_park`: whatever the cause (a watched condition, an envelope breach, Ctrl-C, a
  signal, an I/O error, a bug), a jerk-limited soft stop from the commanded state
  (:func:`soft_stop`), then a slow jerk-limited return to neutral (:func:`park`) when it is safe:
  the motors still on, no fault latched, the link up. After an e-stop, a rig fault or a lost link
  the firmware has cut the motors and they stay off, with one exception (:func:`relieve`): a stall
  or an overload alone (the foot, or the mechanism, resisting) leaves the foot loaded past where it
  gave way, so the host lets the firmware's back-off finish, clears the fault in the homing state
  and parks slowly from the measured pose, away from the resistance. After a breach (the foot seen
  past the envelope, a foot that does not move as the model predicts, a back-off: the stream's
  ``out.breach_t``) nothing new is tried on the foot: the stop is the quickest the firmware's
  acceleration limit allows, and the park first retraces the commanded path back to before the
  trouble began (where the foot has been), then goes to neutral. The moves go through the one
  streaming loop (:mod:`hil.stream`) and are logged as ``stop`` and ``park`` rows; a second
  Ctrl-C e-stops.
"""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from dataclasses import replace
from typing import Callable

import numpy as np

from ankle_ocp.errors import AnkleOcpError, SolverFailure, Terminated
from ankle_ocp.moves import GimbalState, move_to, soft_stop as soft_stop_move
from hil.base import RigError
from hil.stream import OPERATOR_STOP, OperatorStop, Stream, StreamInput, StreamOutput

SIGNALS = tuple(s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s is not None)


@contextmanager
def stop_signals():
    """SIGTERM/SIGHUP → :class:`Terminated` in the main thread (nothing in another thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        raise Terminated(signum, signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def stop_reason(exc: BaseException) -> str:
    """One line saying why a motion loop stopped on ``exc``."""
    if isinstance(exc, OperatorStop):
        return OPERATOR_STOP
    if isinstance(exc, Terminated):
        return f"{exc} (soft stop)"
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted (Ctrl-C)"
    if isinstance(exc, (AnkleOcpError, RigError)):
        return str(exc)
    if isinstance(exc, OSError):
        return f"I/O error: {exc.strerror or exc}"
    return f"internal error ({type(exc).__name__}: {exc})"


def rig_error_reason(stream: Stream, inp: StreamInput, out: StreamOutput, exc: RigError) -> str:
    """The one line of a rig error in a motion loop: the faults it latched (a NACK may reach the
    host before the telemetry that names them), or the back-off's line when the firmware refused
    a setpoint because it backs a gimbal off; a ``stop`` row of the state is logged."""
    reason = str(exc)
    try:
        tm = stream.rig.next_telemetry(timeout_s=0.1)
        if tm.backoff or any(n.startswith("overload") for n in tm.fault_names) or "backoff --" in reason:
            if out.breach_t is None:
                out.breach_t = stream.clock.now() - 1.0
            if "backed off" not in reason:
                reason = stream.backoff_line(out, tm)
        elif tm.fault and "faults:" not in reason:
            reason += f" (faults: {', '.join(tm.fault_names)})"
        inp.phase, inp.plan_k, inp.segment = "stop", None, ""
        stream.unchecked().observe(inp, out)
    except RigError:
        pass
    return reason


#: the return to neutral after a stop is this slow (deg/s per gimbal), whatever the plan's limits
PARK_SPEED_DPS = 10.0
#: ... and the retrace after a breach starts and ends at this acceleration (deg/s²)
RETRACE_ACCEL_DPS2 = 20.0
#: the retrace goes back to this long before the trouble began (s)
RETRACE_BEFORE_S = 0.5
#: hold this long at the end of the soft stop and of the park while the servo settles (logged)
HOLD_S = 0.2
#: the firmware's back-off lasts at most BACKOFF_MAX_MS (3 s); the host waits this long for it
BACKOFF_WAIT_S = 4.0


def _healthy(stream: Stream, out: StreamOutput) -> bool:
    """Motors on, no fault, not backing off, link up: the rig may still be moved by the host."""
    rig = stream.rig
    tm = out.telemetry
    try:
        tm = rig.telemetry(timeout_s=0.2)
    except RigError:
        pass
    if tm is not None and (tm.fault or not tm.enabled or tm.backoff):
        return False
    return bool(getattr(rig, "link_up", True))


def _hold(stream: Stream, inp: StreamInput, out: StreamOutput) -> None:
    inp.target, inp.at, inp.wait_s = None, None, stream.dt
    for _ in range(int(round(HOLD_S / inp.wait_s))):
        stream.update(inp, out)
    inp.wait_s = 0.0


def wait_backoff(stream: Stream, inp: StreamInput, out: StreamOutput) -> None:
    """While the firmware backs a gimbal off: heartbeats and logged rows until it is done (it then
    latches the overload and cuts the motors) or BACKOFF_WAIT_S have passed."""
    inp.phase, inp.plan_k, inp.segment, inp.target, inp.at, inp.wait_s = "stop", None, "", None, None, stream.dt
    quiet = stream.unchecked()
    t_end = stream.clock.now() + BACKOFF_WAIT_S
    try:
        while stream.clock.now() < t_end:
            quiet.update(inp, out)
            if not out.telemetry.backoff:
                return
    except RigError:
        pass
    finally:
        inp.wait_s = 0.0


def quick_limits(stream: Stream):
    """The plan's limits with the firmware's acceleration limit (and a jerk to reach it in 10 ms):
    the stop after a breach, as short as the firmware allows."""
    lim = stream.config.limits
    amax = tuple(getattr(stream.rig.info, "max_acceleration_dps2", None) or lim.max_acceleration_dps2)
    return replace(lim, max_acceleration_dps2=amax, max_jerk_dps3=tuple(a / stream.dt for a in amax))


def retrace_path(out: StreamOutput, here, since: float, dt: float) -> np.ndarray:
    """(n, 2) ψ, θ: from ``here`` back along the commanded trail (``out.trail``) to the setpoint
    sent RETRACE_BEFORE_S before ``since`` (clock time), at PARK_SPEED_DPS with RETRACE_ACCEL_DPS2
    at both ends, from and to rest; joining the trail at its point nearest ``here`` among those sent
    before ``since`` (never one nearer the trouble: the command ran ahead of the foot)."""
    pts = [(t, p, th) for (t, p, th) in out.trail if t >= since - RETRACE_BEFORE_S]
    if len(pts) < 2:
        return np.asarray([here], float)
    back = np.asarray([(p, th) for _, p, th in pts[::-1]], float)
    before = np.asarray([t <= since for t, _, _ in pts[::-1]])   # where the foot was before the trouble
    d = np.where(before, np.hypot(*(back - np.asarray(here, float)).T), np.inf)
    j = int(np.argmin(d)) if before.any() else len(back) - 1
    poly = np.vstack([np.asarray(here, float), back[j:]])
    seg = np.hypot(*np.diff(poly, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    length = s[-1]
    if length < 1e-6:
        return np.asarray([here], float)
    v, a = PARK_SPEED_DPS, RETRACE_ACCEL_DPS2
    t_a = min(v / a, np.sqrt(length / a))
    v_top = a * t_a
    t_c = max(0.0, (length - a * t_a ** 2) / v_top)
    total = 2 * t_a + t_c
    t = np.arange(0.0, total + dt, dt)
    dist = np.where(t < t_a, 0.5 * a * t ** 2,
                    np.where(t < t_a + t_c, 0.5 * a * t_a ** 2 + v_top * (t - t_a),
                             length - 0.5 * a * np.clip(total - t, 0.0, None) ** 2))
    dist = np.clip(dist, 0.0, length)
    return np.column_stack([np.interp(dist, s, poly[:, 0]), np.interp(dist, s, poly[:, 1])])


def _guarded(stream: Stream, move: Callable[[], bool]) -> bool:
    """Run a stop move: a second Ctrl-C e-stops and propagates; a rig error e-stops."""
    try:
        return move()
    except KeyboardInterrupt:
        stream.rig.estop()
        raise
    except (RigError, SolverFailure, AnkleOcpError):
        try:
            stream.rig.estop()
        except RigError:
            pass
        return False


def soft_stop(stream: Stream, inp: StreamInput, out: StreamOutput) -> bool:
    """Jerk-limited to rest from the commanded state ``out.cmd`` (after a breach, at the
    firmware's acceleration limit), then hold briefly (``stop`` rows). Skipped (False) when the
    firmware already cut the motors, backs a gimbal off, or the link is down."""
    if not _healthy(stream, out):
        return False
    quiet = stream.unchecked()

    def move() -> bool:
        limits = quick_limits(stream) if out.breach_t is not None else stream.config.limits
        traj = soft_stop_move(out.cmd, limits, stream.dt)
        inp.phase, inp.plan_k, inp.segment = "stop", None, ""
        quiet.follow(inp, out, traj.pos[1:], traj.vel[1:], traj.acc[1:], stream.clock.now())
        _hold(quiet, inp, out)
        return True

    return _guarded(stream, move)


def park(stream: Stream, inp: StreamInput, out: StreamOutput) -> bool:
    """Slowly back to neutral (``park`` rows) if the rig is healthy; abandoned (motors left to the
    caller to disable) as soon as a fault is latched, the motors go off or the link is lost.
    Returns whether the rig reached neutral."""
    if not _healthy(stream, out):
        return False
    lim = stream.config.limits
    slow = replace(lim, max_velocity_dps=tuple(min(v, PARK_SPEED_DPS) for v in lim.max_velocity_dps))
    quiet = stream.unchecked()

    def move() -> bool:
        start = out.cmd.position_deg                          # where the soft stop left the command
        path = np.empty((0, 2))
        if out.breach_t is not None:                          # back the way the foot came first
            path = retrace_path(out, start, out.breach_t, stream.dt)[1:]
            if len(path):
                start = path[-1]
        mv = move_to(GimbalState.at_rest(start), GimbalState.at_rest([0.0, 0.0]), slow, stream.dt)
        pos = np.vstack([path, mv.pos[1:]])
        zeros = np.zeros((len(path), 2))
        vel, acc = np.vstack([zeros, mv.vel[1:]]), np.vstack([zeros, mv.acc[1:]])
        inp.phase, inp.plan_k, inp.segment = "park", None, ""
        healthy = [True]

        def watch(_k) -> None:
            t = out.telemetry
            if t is None or t.fault or not t.enabled or t.backoff or out.age_s > stream.config.telemetry_timeout_s:
                healthy[0] = False
                raise _ParkAbandoned

        try:
            quiet.follow(inp, out, pos, vel, acc, stream.clock.now(), each=watch)
            _hold(quiet, inp, out)
        except _ParkAbandoned:
            pass
        return healthy[0]

    return _guarded(stream, move)


class _ParkAbandoned(Exception):
    """Internal: the rig stopped being healthy during the park."""


def relieve(stream: Stream, inp: StreamInput, out: StreamOutput) -> str | None:
    """After a stall or an overload and nothing else (:data:`RELIEVABLE_FAULTS`, link up; a
    back-off in progress first finishes): clear it in the homing state, enable (inside the
    session's bounds, which hold neutral) and park slowly from the measured pose. Returns what it
    did, or None when the rig must stay as it is."""
    rig = stream.rig
    try:
        tm = rig.telemetry(timeout_s=0.2)
        if tm.backoff:
            wait_backoff(stream, inp, out)
            tm = rig.next_telemetry(timeout_s=0.2)
    except RigError:
        return None
    if not tm.fault or not set(tm.fault_names) <= RELIEVABLE_FAULTS or not getattr(rig, "link_up", True):
        return None
    names = ", ".join(tm.fault_names)

    def move() -> bool:
        rig.disable()
        with rig.homing():                   # CLEAR_FAULT only in the homing state
            rig.clear_fault()
        rig.enable()                         # inside the session's bounds, which hold neutral
        stream.clock.sleep(2 * stream.dt)
        rig.heartbeat()
        here = rig.telemetry()
        out.cmd = GimbalState.at_rest([here.psi_deg, here.theta_deg])   # the servo holds the measured pose
        return park(stream, inp, out)

    if _guarded(stream, move):
        return f"{names} cleared in the homing state (the foot relieved), then slowly back to neutral"
    return f"{names}: the foot could not be relieved (a second fault), left where it stood"


#: the only faults after which the host moves the rig again (:func:`relieve`)
RELIEVABLE_FAULTS = frozenset({"stall_psi", "stall_theta", "overload_psi", "overload_theta"})


def stop_and_park(stream: Stream, inp: StreamInput, out: StreamOutput) -> str:
    """The one soft-stop path (module docstring). Returns what became of the rig, for the summary."""
    if not soft_stop(stream, inp, out):
        relieved = relieve(stream, inp, out)
        if relieved is not None:
            return f"no soft stop (the motors were cut by the rig); {relieved}"
        return "no soft stop: the motors were already off (cut by the rig, or not on yet), left where it stood"
    if park(stream, inp, out):
        return "soft stop, then back to neutral"
    relieved = relieve(stream, inp, out)
    if relieved is not None:
        return f"soft stop; {relieved}"
    return "soft stop; not back at neutral (the rig was no longer healthy)"
