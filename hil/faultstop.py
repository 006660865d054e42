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
  alone (the foot, or the mechanism, resisting) leaves the foot loaded past where it gave way, so
  the host clears it in the homing state and parks slowly from the measured pose, away from the
  resistance. The moves go through the one streaming loop (:mod:`hil.stream`) and are logged as
  ``stop`` and ``park`` rows; a second Ctrl-C e-stops.
"""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from dataclasses import replace
from typing import Callable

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


def with_latched_faults(reason: str, rig) -> str:
    """``reason`` naming the faults the rig has latched: a refused setpoint (``fault_latched``)
    may reach the host before the telemetry that says which fault cut the motors."""
    if "faults:" in reason:
        return reason
    try:
        tm = rig.next_telemetry(timeout_s=0.1)
    except RigError:
        return reason
    return reason + (f" (faults: {', '.join(tm.fault_names)})" if tm.fault else "")


#: the return to neutral after a stop is this slow (deg/s per gimbal), whatever the plan's limits
PARK_SPEED_DPS = 10.0
#: hold this long at the end of the soft stop and of the park while the servo settles (logged)
HOLD_S = 0.2


def _healthy(stream: Stream, out: StreamOutput) -> bool:
    """Motors on, no fault, link up: the rig may still be moved by the host."""
    rig = stream.rig
    tm = out.telemetry
    try:
        tm = rig.telemetry(timeout_s=0.2)
    except RigError:
        pass
    if tm is not None and (tm.fault or not tm.enabled):
        return False
    return bool(getattr(rig, "link_up", True))


def _hold(stream: Stream, inp: StreamInput, out: StreamOutput) -> None:
    inp.target, inp.at, inp.wait_s = None, None, stream.dt or inp.limits.dt
    for _ in range(int(round(HOLD_S / inp.wait_s))):
        stream.update(inp, out)
    inp.wait_s = 0.0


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
    """Jerk-limited to rest from the commanded state ``out.cmd``, then hold briefly (``stop`` rows).
    Skipped (False) when the firmware already cut the motors or the link is down."""
    if not _healthy(stream, out):
        return False

    def move() -> bool:
        traj = soft_stop_move(out.cmd, inp.limits, stream.dt)
        inp.phase, inp.checks, inp.plan_k, inp.segment = "stop", False, None, ""
        stream.follow(inp, out, traj.pos[1:], traj.vel[1:], traj.acc[1:], stream.clock.now())
        _hold(stream, inp, out)
        return True

    return _guarded(stream, move)


def park(stream: Stream, inp: StreamInput, out: StreamOutput) -> bool:
    """Slowly back to neutral (``park`` rows) if the rig is healthy; abandoned (motors left to the
    caller to disable) as soon as a fault is latched, the motors go off or the link is lost.
    Returns whether the rig reached neutral."""
    if not _healthy(stream, out):
        return False
    lim = inp.limits
    slow = replace(lim, max_velocity_dps=tuple(min(v, PARK_SPEED_DPS) for v in lim.max_velocity_dps))

    def move() -> bool:
        here = GimbalState.at_rest(out.cmd.position_deg)     # where the soft stop left the command
        mv = move_to(here, GimbalState.at_rest([0.0, 0.0]), slow, stream.dt)
        inp.phase, inp.checks, inp.plan_k, inp.segment = "park", False, None, ""
        healthy = [True]

        def watch(_k) -> None:
            t = out.telemetry
            if t is None or t.fault or not t.enabled or out.age_s > inp.telemetry_timeout_s:
                healthy[0] = False
                raise _ParkAbandoned

        try:
            stream.follow(inp, out, mv.pos[1:], mv.vel[1:], mv.acc[1:], stream.clock.now(), each=watch)
            _hold(stream, inp, out)
        except _ParkAbandoned:
            pass
        return healthy[0]

    return _guarded(stream, move)


class _ParkAbandoned(Exception):
    """Internal: the rig stopped being healthy during the park."""


def relieve(stream: Stream, inp: StreamInput, out: StreamOutput) -> str | None:
    """After a stall and nothing else (:data:`RELIEVABLE_FAULTS`, link up): clear it in the homing
    state, enable (inside the session's bounds, which hold neutral) and park slowly from the
    measured pose. Returns what it did, or None when the rig must stay as it is."""
    rig = stream.rig
    try:
        tm = rig.telemetry(timeout_s=0.2)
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
        stream.clock.sleep(2 * (stream.dt or inp.limits.dt))
        rig.heartbeat()
        here = rig.telemetry()
        out.cmd = GimbalState.at_rest([here.psi_deg, here.theta_deg])   # the servo holds the measured pose
        return park(stream, inp, out)

    if _guarded(stream, move):
        return f"{names} cleared in the homing state (the foot relieved), then slowly back to neutral"
    return f"{names}: the foot could not be relieved (a second fault), left where it stood"


#: the only faults after which the host moves the rig again (:func:`relieve`)
RELIEVABLE_FAULTS = frozenset({"stall_psi", "stall_theta"})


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
