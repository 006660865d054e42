"""The twin's time: a tick counter at the firmware's control rate, events scheduled on it, and
the background driver that keeps it in step with the wall clock when the twin runs in real time.

Nothing here knows what a tick does: :class:`hil.sim_rig.SimRig` passes its step function in.
"""
from __future__ import annotations

import heapq
import math
import threading
import time
from typing import Callable, Iterator


class Clock:
    """Simulated time: ``ticks`` control ticks at ``rate_hz``, and the events due on them."""

    def __init__(self, rate_hz: int):
        self.rate_hz = int(rate_hz)
        self.ticks = 0
        self._events: list[tuple[float, int, Callable]] = []
        self._seq = 0

    @property
    def time(self) -> float:
        """Simulated seconds since the start (1 / ``rate_hz`` resolution)."""
        return self.ticks / self.rate_hz

    def ticks_until(self, t_s: float) -> int:
        """How many ticks are still to run before simulated time reaches ``t_s`` (≥ 0)."""
        return max(0, int(math.ceil(t_s * self.rate_hz - 1e-6)) - self.ticks)

    def at(self, t_s: float, fn: Callable) -> None:
        """Schedule ``fn`` for simulated time ``t_s`` (events at the same time run in order)."""
        self._seq += 1
        heapq.heappush(self._events, (float(t_s), self._seq, fn))

    def due(self) -> Iterator[Callable]:
        """The events whose time has come, removed as they are handed out (an event may
        schedule another that is due at once: it is handed out too)."""
        while self._events and self._events[0][0] <= self.time + 1e-9:
            yield heapq.heappop(self._events)[2]


class HostClock:
    """The host's clock on a non-real-time twin (``rig.clock``): sleeping advances the simulation.

    ``rig`` has ``sim_time`` and ``advance_to(t)``; :func:`hil.executor.rig_clock` uses this
    object in place of the wall clock, so host code runs unchanged, faster than real time."""

    realtime = False

    def __init__(self, rig):
        self._rig = rig

    def now(self) -> float:
        return self._rig.sim_time

    def sleep_until(self, t: float) -> None:
        self._rig.advance_to(t)

    def sleep(self, dt: float) -> None:
        self._rig.advance_to(self._rig.sim_time + max(0.0, dt))


class WallClockDriver:
    """Runs ``step()`` once per due tick of ``clock`` in a background thread, against the wall
    clock (``wall0`` = the wall time of simulated time 0), holding ``lock`` and notifying ``cv``
    after each batch. A twin that fell behind by over 50 ticks drops the time it lost rather than
    racing to catch up: the host in the same process was held as long, so a catch-up would
    run the firmware's 200 ms watchdog on time in which no host could send. An exception in the
    thread is kept in :attr:`error` for the host."""

    MAX_BEHIND_TICKS = 50

    def __init__(self, clock: Clock, lock, cv: threading.Condition, step: Callable[[], None]):
        self.clock, self._lock, self._cv, self._step = clock, lock, cv, step
        self.wall0 = 0.0
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def running(self) -> bool:
        return self._thread is not None

    def start(self) -> None:
        self._stop.clear()
        self.wall0 = time.monotonic() - self.clock.time
        self._thread = threading.Thread(target=self._loop, name="sim-rig", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self._thread = None

    def wait_until(self, t_s: float) -> None:
        """Sleep (the caller's thread) until the wall time of simulated time ``t_s``."""
        d = self.wall0 + t_s - time.monotonic()
        if d > 0:
            time.sleep(d)

    def _loop(self) -> None:
        dt = 1.0 / self.clock.rate_hz
        try:
            while not self._stop.is_set():
                due = int((time.monotonic() - self.wall0) / dt)
                n = due - self.clock.ticks
                if n > self.MAX_BEHIND_TICKS:                 # fell far behind: drop time
                    self.wall0 += (n - self.MAX_BEHIND_TICKS) * dt
                    n = self.MAX_BEHIND_TICKS
                if n > 0:
                    with self._lock:
                        for _ in range(n):
                            self._step()
                        self._cv.notify_all()
                time.sleep(0.001)
        except BaseException as exc:  # noqa: BLE001 - reported to the host on its next call
            self.error = exc
