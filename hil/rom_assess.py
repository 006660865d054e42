"""The patient's passive range of motion as the rig measures it: ``ankle-ocp rom``.

With the foot strapped and a model of its axes, for each exercise direction (DF, PF about the
model's TTJ, INV, EV about its STJ, the other joint held at neutral) the rig moves slowly
(:data:`SPEED_DPS` of joint angle) from neutral outwards until either motor's current rises by
:data:`MARGIN_A` over its free-motion level (the highest 0.2 s mean of the 2 s that ended 0.5 s
before: the gimbals' speeds change slowly along the path, and a slowly moving gimbal steps one
count at a time, each step a burst of friction current), or a hard cap of angle is reached. Inside its range a foot offers (almost)
nothing; past it the tissues resist steeply, the servo pushes harder and its motor draws more:
the angle where that rise began, read about the model's axes from the encoders, is the end of the
passive range in that direction. Then the rig backs off the way it came (the stop path after a
breach, :mod:`hil.faultstop`) and returns to neutral before the next direction.

Every motion goes through the one streaming loop (:mod:`hil.stream`): the cap is the envelope
(a setpoint past it is never sent), the foot must move as the model predicts
(:mod:`ankle_ocp.consistency`), and the firmware's current limit backs a gimbal off if the host
failed to stop. The result (:class:`RomAssessment`) is written by
:mod:`ankle_ocp.formats.rom_assessment`; it becomes the protocol's ROM only once a clinician
accepts it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ankle_ocp.consistency import ModelConsistency
from ankle_ocp.envelope import ModelEnvelope
from ankle_ocp.errors import BadInput
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from hil.base import Rig, RigError, limit_ma
from ankle_ocp.moves import GimbalState
from hil.executor import RunAborted
from hil.faultstop import rig_error_reason, stop_and_park, stop_reason as fault_reason, stop_signals
from hil.stream import (Controls, OperatorStop, Stream, StreamConfig, StreamInput, StreamOutput, rig_clock,
                        quiet_gc, start_motion)
from trajectories.paths import GimbalMap

DIRECTIONS = ("DF", "PF", "INV", "EV")
#: the assessment moves this slowly, deg/s of joint angle (reached after ACCEL_S)
SPEED_DPS = 2.0
ACCEL_S = 0.5
#: resistance is looked for from this angle on (deg): the free-motion current is known by then
BASELINE_DEG = 2.5
#: resistance: a motor's current, averaged over WINDOW_S, this far above its free-motion level, the
#: highest such average of the BASELINE_S that ended LEAD_S before
MARGIN_A = 0.1
WINDOW_S = 0.2
BASELINE_S = 2.0
LEAD_S = 0.5
#: ... and never under the friction current of a moving motor (Coulomb 4 mN m / Kt): a gimbal that
#: barely moves draws nothing between its steps, then a whole step's burst
FREE_FLOOR_A = 0.2
#: the hard cap of each direction when none is given (deg): past any normal adult's passive range
DEFAULT_CAP = Rom(35.0, 60.0, 45.0, 30.0)


@dataclass
class Direction:
    """One direction's result (degrees of that clinical angle, amperes)."""

    name: str                           #: DF, PF, INV or EV
    cap_deg: float
    onset_deg: float | None = None      #: where the current began to rise: the end of the passive ROM
    reached_deg: float = 0.0            #: the furthest measured angle in this direction
    free_current_a: tuple[float, float] = (math.nan, math.nan)
    current_at_onset_a: tuple[float, float] = (math.nan, math.nan)
    stopped_by: str = ""                #: resistance, cap, or the reason of another stop

    def text(self) -> str:
        if self.onset_deg is not None:
            return (f"{self.name}: resistance from {self.onset_deg:.1f} deg (reached {self.reached_deg:.1f} deg; "
                    f"free current {max(self.free_current_a):.2f} A)")
        return f"{self.name}: no resistance up to {self.reached_deg:.1f} deg ({self.stopped_by})"


@dataclass
class RomAssessment:
    """The measured end-feel in each direction, about ``model``'s axes."""

    directions: list[Direction]
    model_name: str
    side: str
    speed_dps: float = SPEED_DPS
    margin_a: float = MARGIN_A
    current_limit_a: tuple[float, float] = (0.0, 0.0)
    notes: list[str] = field(default_factory=list)

    def rom(self) -> dict[str, float | None]:
        """The measured ROM per direction (deg), None where no resistance was found up to the cap."""
        return {d.name.lower(): d.onset_deg for d in self.directions}

    def lines(self) -> list[str]:
        return [d.text() for d in self.directions]


def direction_path(model: PatientModel, name: str, cap_deg: float, limits: RigLimits,
                   speed_dps: float = SPEED_DPS) -> tuple[np.ndarray, np.ndarray]:
    """(clinical angle (n,), gimbal ψ, θ (n, 2)) of one direction at the control rate: from rest at
    neutral, accelerating over ACCEL_S to ``speed_dps``, up to ``cap_deg`` (or to where the path
    leaves the rig range, which then caps it)."""
    if name not in DIRECTIONS:
        raise BadInput(f"direction must be one of {', '.join(DIRECTIONS)}, got {name!r}")
    dt = limits.dt
    a = speed_dps / ACCEL_S
    t_end = ACCEL_S / 2 + cap_deg / speed_dps
    t = np.arange(0.0, t_end + dt, dt)
    x = np.minimum(np.where(t < ACCEL_S, 0.5 * a * t ** 2, 0.5 * a * ACCEL_S ** 2 + speed_dps * (t - ACCEL_S)), cap_deg)
    clin = np.zeros((len(x), 2))
    col, sign = {"DF": (0, 1.0), "PF": (0, -1.0), "INV": (1, 1.0), "EV": (1, -1.0)}[name]
    clin[:, col] = sign * x
    gm = GimbalMap(model)
    g = gm.gimbal(gm.joint_of_clinical(clin))[:, :2]
    lo, hi = limits.lower_deg, limits.upper_deg
    inside = np.all((g >= lo) & (g <= hi) & np.isfinite(g), axis=1)
    n = int(np.argmin(inside)) if not inside.all() else len(g)
    return x[:n], g[:n]


def assess_rom(rig: Rig, model: PatientModel, *, model_name: str = "the model", limits: RigLimits | None = None,
               cap: Rom = DEFAULT_CAP, directions=DIRECTIONS, speed_dps: float = SPEED_DPS,
               margin_a: float = MARGIN_A, current_limit_a=None, zero: bool = False,
               echo: Callable[[str], None] | None = print, controls: Controls | None = None) -> RomAssessment:
    """Measure the passive ROM of the foot on ``rig`` about ``model``'s axes (module docstring).
    Raises :class:`~hil.executor.RunAborted` (exit 3) when a stop other than the foot's own
    resistance ends a direction (after the soft stop and, where safe, the return to neutral);
    Ctrl-C, a signal or ``controls``' stop request: the same soft stop, then the KeyboardInterrupt
    (an :class:`~hil.stream.OperatorStop` carries the directions done as ``partial``)."""
    limits = limits or RigLimits()
    dt = limits.dt
    caps = {"DF": cap.df, "PF": cap.pf, "INV": cap.inv, "EV": cap.ev}
    paths = {d: direction_path(model, d, caps[d], limits, speed_dps) for d in directions}
    envelope = ModelEnvelope(model, cap)
    cfg = StreamConfig(limits, envelope, consistency=ModelConsistency(model, model_name),
                       current_limit_a=tuple(x / 1000.0 for x in limit_ma(current_limit_a)))
    clock = rig_clock(rig)
    results: list[Direction] = []
    with stop_signals(), quiet_gc(), rig:
        stream = Stream(rig, cfg, clock, None, dt, controls)
        inp, out = StreamInput(), StreamOutput()
        everything = np.vstack([p[1] for p in paths.values()] + [np.zeros((1, 2))])
        out.telemetry = start_motion(rig, clock, dt, zero, everything, cfg.current_limit_a)
        for d in directions:
            x, g = paths[d]
            try:
                res = _one_direction(stream, inp, out, model, d, min(caps[d], float(x[-1])), x, g, margin_a,
                                     "cap" if x[-1] >= caps[d] - 1e-6 else "the rig range")
            except OperatorStop as exc:
                exc.partial = RomAssessment(results, model_name, model.side, speed_dps, margin_a, cfg.current_limit_a)
                raise
            results.append(res)
            if echo is not None:
                echo(res.text())
            if res.stopped_by not in ("resistance", "cap", "the rig range"):
                rig.disable()
                raise RunAborted(f"rom assessment stopped in {d}: {res.stopped_by}")
        rig.disable()
    return RomAssessment(results, model_name, model.side, speed_dps, margin_a, cfg.current_limit_a)


def _clinical_angle(envelope: ModelEnvelope, name: str, tm) -> float:
    df, inv = envelope.joint_angles([tm.psi_deg], [tm.theta_deg], [tm.phi_deg])[0]
    return float({"DF": df, "PF": -df, "INV": inv, "EV": -inv}[name])


def _one_direction(stream: Stream, inp: StreamInput, out: StreamOutput, model: PatientModel, name: str,
                   cap_deg: float, x: np.ndarray, g: np.ndarray, margin_a: float, end: str) -> Direction:
    """Out along one direction until the current rises (or the cap), then back to neutral."""
    env = stream.config.envelope
    dt = stream.dt
    res = Direction(name, cap_deg)
    seen: list[tuple[float, float, float, float]] = []     # (measured angle, t, current psi, theta)
    means: list[np.ndarray] = []
    win = max(1, int(round(WINDOW_S / dt)))

    def each(_k) -> None:
        tm = out.telemetry
        now = stream.clock.now()
        ang = _clinical_angle(env, name, tm)
        res.reached_deg = max(res.reached_deg, ang)
        seen.append((ang, now, *tm.current_a))
        means.append(np.mean([c[2:] for c in seen[-win:]], axis=0))   # each motor's current over WINDOW_S
        if ang < BASELINE_DEG + 0.5 or out.stop is not None:
            return
        # the free-motion level: the highest WINDOW_S mean of the BASELINE_S that ended LEAD_S ago (a
        # slowly moving gimbal steps a count at a time, each step a burst of its friction current)
        base = [m for c, m in zip(seen, means) if now - LEAD_S - BASELINE_S <= c[1] < now - LEAD_S and c[0] >= 0.5]
        if not base:
            return
        free = np.maximum(np.max(base, axis=0), FREE_FLOOR_A)
        recent = means[-1]
        if np.max(recent - free) > margin_a:
            lag = (len(seen[-win:]) - 1) / 2                # the window's mean lags by half of it
            j = max(0, len(seen) - 1 - int(round(lag)))
            res.onset_deg = seen[j][0]
            res.free_current_a = tuple(float(c) for c in free)
            res.current_at_onset_a = tuple(float(c) for c in recent)
            res.stopped_by = "resistance"
            out.stop = (f"{name}: the current rose {np.max(recent - free):.2f} A over the free-motion current at "
                        f"{res.onset_deg:.1f} deg")
            out.breach_t = seen[j][1]

    out.stop, out.breach_t = None, None
    tm = out.telemetry
    out.cmd = GimbalState.at_rest([tm.psi_deg, tm.theta_deg])
    v = np.gradient(g, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    inp.phase, inp.plan_k, inp.segment = "move", None, name.lower()
    try:
        done = stream.follow(inp, out, g, v, a, stream.clock.now(), each=each)
    except RigError as exc:
        out.stop = rig_error_reason(stream, inp, out, exc)
        done = False
    except (KeyboardInterrupt, Exception) as exc:           # Ctrl-C, a signal, a bug: the one stop path
        out.stop = fault_reason(exc)
        after = stop_and_park(stream, inp, out)
        if isinstance(exc, KeyboardInterrupt):
            raise
        raise RunAborted(f"rom assessment stopped in {name}: {out.stop}; {after}") from exc
    if done:
        res.stopped_by = end
        out.breach_t = None
    elif res.stopped_by != "resistance":
        res.stopped_by = out.stop or "stopped"
    after = stop_and_park(stream, inp, out)
    if not after.endswith("back to neutral"):
        res.stopped_by = f"{res.stopped_by}; {after}"
    return res
