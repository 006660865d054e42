"""The one path every fault takes while the rig moves (``run`` and ``acquire``).

* :func:`stop_signals`: while the rig moves, SIGTERM and SIGHUP raise
  :class:`~ankle_ocp.errors.Terminated` (a KeyboardInterrupt) in the main thread, so a ``kill`` or
  a closed terminal is handled like Ctrl-C: soft stop, rows kept, a summary, one line.
* :func:`stop_reason`: the one-line reason for any exception caught in a motion loop (an I/O
  error such as a full disk, a bug), so the loop soft-stops instead of e-stopping.
* :func:`host_side`: whether the stop was the host's doing (a signal, an I/O error, a bug): the
  rig itself is fine, so after the soft stop it may be taken back to neutral (:func:`park`).
"""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

from ankle_ocp.errors import AnkleOcpError, Terminated
from ankle_ocp.moves import GimbalState, move_to
from hil.base import RigError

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
    if isinstance(exc, Terminated):
        return f"{exc} (soft stop)"
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted (Ctrl-C)"
    if isinstance(exc, (AnkleOcpError, RigError)):
        return str(exc)
    if isinstance(exc, OSError):
        return f"I/O error: {exc.strerror or exc}"
    return f"internal error ({type(exc).__name__}: {exc})"


def host_side(exc: BaseException | None) -> bool:
    """A stop caused by the host (signal, I/O error, bug), not by the rig or the patient."""
    if exc is None or isinstance(exc, RigError):
        return False
    if isinstance(exc, KeyboardInterrupt):
        return isinstance(exc, Terminated)      # Ctrl-C: the clinician stopped it where it is
    return isinstance(exc, Exception)


def park(rig, clock, limits, dt: float) -> bool:
    """After a soft stop: move jerk-limited back to neutral, if the rig is healthy (motors on, no
    fault, link up). A rig error on the way e-stops. Returns whether the rig reached neutral."""
    try:
        tm = rig.telemetry(timeout_s=0.2)
    except RigError:
        return False
    if tm.fault or not tm.enabled or not getattr(rig, "link_up", True):
        return False
    try:
        here = GimbalState.at_rest([tm.psi_cmd_deg, tm.theta_cmd_deg])
        mv = move_to(here, GimbalState.at_rest([0.0, 0.0]), limits, dt)
        t0 = clock.now()
        for j in range(1, len(mv.pos)):
            clock.sleep_until(t0 + (j - 1) * dt)
            rig.send_setpoint(float(mv.pos[j, 0]), float(mv.pos[j, 1]), dt)
            rig.telemetry()
        for _ in range(int(round(0.2 / dt))):
            clock.sleep(dt)
            rig.heartbeat()
        return True
    except KeyboardInterrupt:
        rig.estop()
        raise
    except (RigError, AnkleOcpError):
        try:
            rig.estop()
        except RigError:
            pass
        return False
