"""The bring-up check of the current sensing (hil/firmware/WIRING.md §8; §7, step 6 of the first
power-on): both currents at rest, then one gimbal moved slowly up and down with a known weight on
it. No foot in the rig.

* **at rest**, motors off: each sense reads (almost) nothing and ENABLE calibrates (the firmware
  refuses ENABLE with NACK ``sense`` otherwise: a broken or shorted wire, a stuck driver);
* **free**: the gimbal moved ±``amplitude_deg`` at ``speed_dps`` draws its friction current, neither
  nothing (a sense that reads too little) nor more than the limit;
* **known load**: with a weight putting ``load_nm`` on that gimbal (positive: pushing it towards
  increasing angle), moving against it the motor carries the load over the worm's efficiency and
  moving with it the self-locking worm still needs load·(1/η − 2): the difference of the two
  currents is 2·load/(N·Kt), whatever the efficiency. The weight read back from the currents must
  be within ``tolerance`` of the weight put on.

:func:`current_check` returns the readings and a verdict per step, so that a bad sense is found
before a patient is strapped in.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hil.base import Rig, RigError
from hil.stream import rig_clock

#: the motor constant and the gear ratio the load is read back with (hil/twin/plant.py, the
#: emulator's MOTOR; a real rig's from its motor's datasheet)
KT_NM_PER_A = 12.0 / 628.3
GEAR = 548.0
#: at rest a sense reads at most this (A)
REST_MAX_A = 0.05
#: free motion: the friction current lies in this range (A)
FREE_A = (0.08, 0.6)


@dataclass
class CurrentCheck:
    """The readings (A, N m) and whether each step passed (``problems`` empty)."""

    rest_a: tuple[float, float]
    free_a: tuple[float, float] = (float("nan"), float("nan"))       #: the moved gimbal: out, back
    load_nm: float | None = None
    read_load_nm: float | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        out = [f"at rest: psi {self.rest_a[0]:.3f} A, theta {self.rest_a[1]:.3f} A (at most {REST_MAX_A:g} A)",
               f"moving: {self.free_a[0]:.3f} A one way, {self.free_a[1]:.3f} A the other"]
        if self.load_nm is not None:
            out.append(f"known load {self.load_nm:.2f} N m, read back from the currents {self.read_load_nm:.2f} N m")
        out += [f"PROBLEM: {p}" for p in self.problems] or ["current sensing: OK"]
        return out


def _mean_current(rig: Rig, clock, axis: int, target: float, other: float, speed_dps: float) -> float:
    """Move ``axis`` to ``target`` at ``speed_dps`` (setpoints at 100 Hz) and return its motor's
    mean current over the middle half of the move (constant speed)."""
    tm = rig.telemetry()
    here = (tm.psi_deg, tm.theta_deg)[axis]
    n = max(2, int(abs(target - here) / speed_dps / 0.01))
    cur = []
    t0 = clock.now()
    for k in range(1, n + 1):
        x = here + (target - here) * k / n
        rig.send_setpoint(*((x, other) if axis == 0 else (other, x)), 0.01)
        clock.sleep_until(t0 + k * 0.01)
        if n // 4 <= k <= 3 * n // 4:
            cur.append(rig.telemetry().current_a[axis])
    for _ in range(30):                                          # settle, the watchdog fed
        rig.heartbeat()
        clock.sleep(0.01)
    return float(np.mean(cur))


def current_check(rig: Rig, axis: str = "theta", load_nm: float | None = None, amplitude_deg: float = 5.0,
                  speed_dps: float = 5.0, tolerance: float = 0.3) -> CurrentCheck:
    """Run the check on a connected, homed rig (module docstring); disables the motors at the end."""
    i = ("psi", "theta").index(axis)
    clock = rig_clock(rig)
    tm = rig.telemetry()
    res = CurrentCheck(rest_a=tm.current_a)
    for name, c in zip(("psi", "theta"), tm.current_a):
        if c > REST_MAX_A:
            res.problems.append(f"the {name} sense reads {c:.3f} A with the motors off (a short, a stuck driver)")
    here = (tm.psi_deg, tm.theta_deg)
    box = [(here[k] - amplitude_deg - 2, here[k] + amplitude_deg + 2) for k in (0, 1)]
    rig.set_bounds(*box, current_limit_a=getattr(rig.info, "current_ceiling_a", None))   # no foot: the ceiling
    try:
        rig.enable()
    except RigError as exc:
        res.problems.append(f"ENABLE refused: {exc}")
        return res
    try:
        other = here[1 - i]
        up = _mean_current(rig, clock, i, here[i] + amplitude_deg, other, speed_dps)
        down = _mean_current(rig, clock, i, here[i] - amplitude_deg, other, speed_dps)
        _mean_current(rig, clock, i, here[i], other, speed_dps)
    finally:
        rig.disable()
    res.free_a = (up, down)
    lo, hi = FREE_A
    if load_nm is None:
        for d, c in (("up", up), ("down", down)):
            if not lo <= c <= hi:
                res.problems.append(f"moving {axis} {d} drew {c:.3f} A, expected {lo:g}..{hi:g} A (friction only)")
        return res
    res.load_nm = float(load_nm)
    # moving up is against a load that pushes down (negative) and with one that pushes up
    against, along = (up, down) if load_nm < 0 else (down, up)
    res.read_load_nm = (against - along) * GEAR * KT_NM_PER_A / 2.0
    if abs(res.read_load_nm - abs(load_nm)) > tolerance * abs(load_nm):
        res.problems.append(f"the {axis} currents read a load of {res.read_load_nm:.2f} N m for the {abs(load_nm):.2f} N m "
                            f"put on (more than {tolerance:.0%} off: the sense's gain or the wiring)")
    return res
