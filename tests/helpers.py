"""Helpers shared by the tests: a heartbeat thread, arming, the twin's truth, the fast sim-rig factory, the model schema."""
from __future__ import annotations

import json
import threading

import jsonschema

from ankle_ocp.model import SCHEMA_FILE
from hil.homing import ZeroStore, home
from hil.sim_rig import SimRig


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


def home_sim(rig, rig_id: str = "sim") -> None:
    """Home a SimRig that stands at its true neutral (the operator's confirmation given), then close it."""
    try:
        home(rig, ZeroStore(), rig_id, lambda text: True, forget=True, echo=None)   # a new twin: no past pose
    finally:
        rig.close()


def track_truth(rig: SimRig, every_s: float = 0.005) -> list[dict]:
    """The twin's plant truth every ``every_s`` of simulated time, into the list returned."""
    seen: list[dict] = []

    def look(r: SimRig) -> None:
        seen.append(r.truth())
        r.after(every_s, look)

    rig.at(0.0, look)
    return seen


def fast_sim_factory(made: list, events: list):
    """The one rig factory (``hil.rig.open_rig``) replaced for ``--rig sim``: a non-real-time SimRig
    (simulated clock) homed at its true neutral, each made rig appended to ``made`` with the (t_s, callback) ``events`` scheduled."""
    def factory(spec, sim_axes, **kw):
        assert spec == "sim"
        kw.pop("realtime", None)
        rig = SimRig(sim_axes=sim_axes, realtime=False, **kw)
        home_sim(rig)                  # the twin is made at its true neutral: homed as an operator would
        for t, fn in events:
            rig.at(t, fn)
        made.append(rig)
        return rig

    return factory


_VALIDATOR = jsonschema.Draft202012Validator(json.loads(SCHEMA_FILE.read_text()))


def schema_errors(d) -> list[str]:
    """What the published model JSON Schema finds wrong with the model dict ``d`` (empty: valid)."""
    return [e.message for e in _VALIDATOR.iter_errors(d)]
