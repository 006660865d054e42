"""Jerk-limited state-to-state moves of the two gimbals with ruckig.

Only ruckig's *time-synchronised state-to-state* calculation is used (one target state, no
intermediate waypoints — those need ruckig's cloud service). Three entry points:

* :func:`move_to` — offline: the time-optimal jerk-limited move from any state to a target state,
  sampled at ``dt`` (duration rounded up to a whole number of periods, so the last sample is the
  target exactly).
* :func:`soft_stop` — offline: jerk-limited stop from any state (velocity control to zero velocity
  and acceleration); used when a run is interrupted or a fault latches.
* :class:`OnlineMover` — stateful, for a control loop: one :meth:`OnlineMover.update` per tick gives
  the next set-point; :meth:`OnlineMover.set_target` retargets at any time, :meth:`OnlineMover.stop`
  switches to a soft stop.

Units are degrees, °/s, °/s², °/s³; index 0 is the outer gimbal (ψ), 1 the inner (θ).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from ruckig import (ControlInterface, DurationDiscretization, InputParameter, OutputParameter, Result, Ruckig,
                    Synchronization, Trajectory as _RuckigTrajectory)

from ankle_ocp.errors import SolverFailure
from ankle_ocp.limits import RigLimits

NDOF = 2
_OK = (Result.Working, Result.Finished)


def _vec2(x: object) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, NDOF)
    if a.size != NDOF:
        raise ValueError(f"expected {NDOF} values, got {a.size}")
    return a


@dataclass
class GimbalState:
    """Kinematic state of the two gimbals ``[outer ψ, inner θ]`` in degrees (and /s, /s²)."""

    position_deg: np.ndarray = field(default_factory=lambda: np.zeros(NDOF))
    velocity_dps: np.ndarray = field(default_factory=lambda: np.zeros(NDOF))
    acceleration_dps2: np.ndarray = field(default_factory=lambda: np.zeros(NDOF))

    def __post_init__(self) -> None:
        self.position_deg = _vec2(self.position_deg)
        self.velocity_dps = _vec2(self.velocity_dps)
        self.acceleration_dps2 = _vec2(self.acceleration_dps2)

    @classmethod
    def at_rest(cls, position_deg: object = (0.0, 0.0)) -> "GimbalState":
        return cls(_vec2(position_deg))

    def is_at_rest(self, tol: float = 1e-9) -> bool:
        return bool(np.all(np.abs(self.velocity_dps) <= tol) and np.all(np.abs(self.acceleration_dps2) <= tol))


@dataclass
class Trajectory:
    """Samples of a gimbal motion at a fixed period: ``t`` (N,), ``pos``/``vel``/``acc``/``jerk`` (N, 2)."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    duration: float

    def __len__(self) -> int:
        return len(self.t)


def _input(current: GimbalState, limits: RigLimits) -> InputParameter:
    inp = InputParameter(NDOF)
    inp.current_position = list(current.position_deg)
    inp.current_velocity = list(current.velocity_dps)
    inp.current_acceleration = list(current.acceleration_dps2)
    inp.max_velocity = list(limits.vmax)
    inp.max_acceleration = list(limits.amax)
    inp.max_jerk = list(limits.jmax)
    inp.synchronization = Synchronization.Time
    return inp


def _sample(traj: _RuckigTrajectory, dt: float) -> Trajectory:
    duration = float(traj.duration)
    n = int(round(duration / dt))
    if n * dt < duration - 1e-9:
        n += 1
    t = np.arange(n + 1) * dt
    pos = np.empty((n + 1, NDOF))
    vel = np.empty_like(pos)
    acc = np.empty_like(pos)
    for k, tk in enumerate(t):
        p, v, a = traj.at_time(min(float(tk), duration))
        pos[k], vel[k], acc[k] = p, v, a
    jerk = np.zeros_like(acc)
    if n > 0:
        jerk[1:] = np.diff(acc, axis=0) / dt
    return Trajectory(t, pos, vel, acc, jerk, duration)


def _calculate(inp: InputParameter, dt: float, what: str) -> Trajectory:
    otg = Ruckig(NDOF, dt)
    traj = _RuckigTrajectory(NDOF)
    try:
        result = otg.calculate(inp, traj)
    except RuntimeError as exc:  # ruckig raises on invalid input in some builds
        raise SolverFailure(f"ruckig could not compute the {what}: {exc}") from None
    if result not in _OK:
        raise SolverFailure(f"ruckig could not compute the {what} (result {result.name})")
    return _sample(traj, dt)


def move_to(current: GimbalState, target: GimbalState, limits: RigLimits, dt: float | None = None) -> Trajectory:
    """Time-optimal jerk-limited, time-synchronised move from ``current`` to ``target``, sampled at ``dt``.

    Time-synchronised, not phase-synchronised: a phase-synchronised move is a straight line in
    (ψ, θ), but it scales the shorter gimbal's jerk and acceleration down by the distance ratio, so
    each gimbal arrives at a pose differently from move to move, and that makes the rest position
    of ``hil.acquire``'s outward approach less repeatable. The path of a time-synchronised move is curved in (ψ, θ); :func:`identification.design.design`
    keeps it inside the ROM. The duration is a whole number of periods (ruckig's discrete
    duration), so the last sample is ``target`` exactly. Raises :class:`SolverFailure` if ruckig
    finds no trajectory.
    """
    dt = limits.dt if dt is None else float(dt)
    inp = _input(current, limits)
    inp.target_position = list(target.position_deg)
    inp.target_velocity = list(target.velocity_dps)
    inp.target_acceleration = list(target.acceleration_dps2)
    inp.duration_discretization = DurationDiscretization.Discrete
    return _calculate(inp, dt, "gimbal move")


def soft_stop(current: GimbalState, limits: RigLimits, dt: float | None = None) -> Trajectory:
    """Jerk-limited stop from any state: velocity control to zero velocity and acceleration."""
    dt = limits.dt if dt is None else float(dt)
    inp = _input(current, limits)
    inp.control_interface = ControlInterface.Velocity
    inp.target_velocity = [0.0] * NDOF
    inp.target_acceleration = [0.0] * NDOF
    inp.duration_discretization = DurationDiscretization.Discrete
    out = _calculate(inp, dt, "soft stop")
    out.vel[-1] = 0.0
    out.acc[-1] = 0.0
    return out


def rest_to_rest_path(points_deg: object, limits: RigLimits, start_deg: object = (0.0, 0.0),
                      dt: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The jerk-limited path from ``start_deg`` through ``points_deg`` (n, 2), stopping at each:
    one :func:`move_to` per leg, sampled at ``dt``. This is the path a pattern's poses are visited
    along (a continuous sweep, and the stop-and-go tour without its settling), so it is what a
    ROM check between the poses must look at. Returns t (N,), (ψ, θ) (N, 2), the index of the point
    each sample moves to (N,), and the arrival times (n + 1,, from t = 0 at the start)."""
    state = GimbalState.at_rest(start_deg)
    ts, ps, tgt, arrive = [np.zeros(1)], [state.position_deg[None, :]], [np.zeros(1, int)], [0.0]
    t0 = 0.0
    for k, target in enumerate(np.asarray(points_deg, float).reshape(-1, 2)):
        tr = move_to(state, GimbalState.at_rest(target), limits, dt)
        ts.append(t0 + tr.t[1:])
        ps.append(tr.pos[1:])
        tgt.append(np.full(len(tr.t) - 1, k))
        t0 += tr.t[-1]
        arrive.append(t0)
        state = GimbalState.at_rest(target)
    return np.concatenate(ts), np.vstack(ps), np.concatenate(tgt), np.array(arrive)


def move_duration(start_deg: object, end_deg: object, limits: RigLimits, *, whole_periods: bool = False) -> float:
    """Duration (s) of ruckig's time-optimal, time-synchronised rest-to-rest move between two
    gimbal poses: exact (continuous), or with ``whole_periods`` rounded up to whole control periods
    as a sampled move (:func:`move_to`) takes, memoised (the excitation design asks for thousands).

    A rest-to-rest move's duration depends only on the distance per gimbal (the limits are
    symmetric), so the memo is keyed on (|Δψ|, |Δθ|) and the limits.
    """
    if not whole_periods:
        return _duration(tuple(_vec2(start_deg)), tuple(_vec2(end_deg)), limits)
    d = np.abs(_vec2(end_deg) - _vec2(start_deg))
    if np.all(d <= 1e-12):
        return 0.0
    return _whole_periods(round(float(d[0]), 9), round(float(d[1]), 9), tuple(limits.vmax), tuple(limits.amax),
                          tuple(limits.jmax), float(limits.dt))


def _duration(start: tuple, end: tuple, limits) -> float:
    inp = _input(GimbalState.at_rest(start), limits)
    inp.target_position = list(end)
    traj = _RuckigTrajectory(NDOF)
    result = Ruckig(NDOF).calculate(inp, traj)
    if result not in _OK:
        raise SolverFailure(f"ruckig could not compute the gimbal move of ({end[0] - start[0]:g}, "
                            f"{end[1] - start[1]:g}) deg (result {result.name})")
    return float(traj.duration)


@dataclass(frozen=True)
class _Limits:
    """The three limits :func:`_input` reads, hashable for the memo."""

    vmax: tuple
    amax: tuple
    jmax: tuple


@lru_cache(maxsize=200_000)
def _whole_periods(d0: float, d1: float, vmax: tuple, amax: tuple, jmax: tuple, dt: float) -> float:
    duration = _duration((0.0, 0.0), (d0, d1), _Limits(vmax, amax, jmax))
    return math.ceil(duration / dt - 1e-9) * dt


class OnlineMover:
    """Jerk-limited set-point generator for a control loop (one :meth:`update` per tick).

    >>> mover = OnlineMover(limits)                # starts at rest at neutral
    >>> mover.set_target([10, -5])                 # retarget at any time (rest at the target)
    >>> while not mover.finished: state = mover.update()
    >>> mover.stop()                               # soft stop from whatever state it is in
    """

    def __init__(self, limits: RigLimits, current: GimbalState | None = None, dt: float | None = None):
        self.limits = limits
        self.dt = limits.dt if dt is None else float(dt)
        self._otg = Ruckig(NDOF, self.dt)
        self._out = OutputParameter(NDOF)
        self._inp = _input(current or GimbalState(), limits)
        self._inp.target_position = list(self._inp.current_position)
        self._inp.target_velocity = [0.0] * NDOF
        self._inp.target_acceleration = [0.0] * NDOF
        self._finished = True
        self.time = 0.0

    @property
    def state(self) -> GimbalState:
        i = self._inp
        return GimbalState(np.array(i.current_position), np.array(i.current_velocity), np.array(i.current_acceleration))

    @property
    def finished(self) -> bool:
        """True once the current target (or stop) has been reached."""
        return self._finished

    def set_target(self, position_deg: object, velocity_dps: object = 0.0, acceleration_dps2: object = 0.0) -> None:
        """Move (time-synchronised, jerk-limited) to a new target state from wherever it is now."""
        self._inp.control_interface = ControlInterface.Position
        self._inp.target_position = list(_vec2(position_deg))
        self._inp.target_velocity = list(_vec2(velocity_dps))
        self._inp.target_acceleration = list(_vec2(acceleration_dps2))
        self._finished = False

    def stop(self) -> None:
        """Soft stop: bring velocity and acceleration to zero as fast as the limits allow."""
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.target_velocity = [0.0] * NDOF
        self._inp.target_acceleration = [0.0] * NDOF
        self._finished = False

    def update(self) -> GimbalState:
        """Advance one control period; returns the new set-point state."""
        if self._finished:
            self.time += self.dt
            s = self.state
            return GimbalState(s.position_deg, np.zeros(NDOF), np.zeros(NDOF))
        result = self._otg.update(self._inp, self._out)
        if result not in _OK:
            raise SolverFailure(f"ruckig online update failed (result {result.name})")
        self._out.pass_to_input(self._inp)
        self.time += self.dt
        if result == Result.Finished:
            self._finished = True
            if self._inp.control_interface == ControlInterface.Velocity:
                # hold where the stop ended
                self._inp.control_interface = ControlInterface.Position
                self._inp.target_position = list(self._inp.current_position)
        return self.state
