"""Helpers shared by the emulator tests."""
from __future__ import annotations

import threading


class Heartbeat:
    """Keep the watchdog fed from a thread (so that it is not what stops the motors)."""

    def __init__(self, rig, period=0.03):
        self.rig, self.period = rig, period
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.stop.wait(self.period):
            try:
                self.rig.heartbeat()
            except Exception:
                return

    def __enter__(self):
        self.th.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.th.join()


def arm(rig, psi=(-40.0, 40.0), theta=(-40.0, 40.0), zero=True):
    """Protocol 2 start of motion: (homing: ZERO), SET_BOUNDS, ENABLE."""
    if zero:
        with rig.homing():
            rig.zero()
    rig.set_bounds(psi, theta)
    rig.enable()
