"""The rig interface every back-end implements: ``sim``, ``emulator`` and a real serial port.

A :class:`Rig` is the host's view of the gimbal device (two driven gimbals ψ, θ and the passive
platform yaw φ, all measured by encoders on the firmware side). Back-ends:

* ``hil.sim_rig.SimRig``         -- in-process digital twin (no firmware),
* ``hil.emulator_rig.EmulatorRig`` -- the real firmware on an emulated ATmega2560 (simavr) with a
  simulated plant, talked to over a pseudo-terminal,
* ``hil.serial_rig.SerialRig``    -- the real board on a serial port.

Use :func:`open_rig` to pick one from a ``--rig`` string. Typical use::

    from hil.rig import open_rig
    with open_rig("emulator", sim_axes=(10, 79, 42, 22)) as rig:   # connect() + handshake
        info = rig.info                       # FirmwareInfo
        with rig.homing():                     # ZERO / CLEAR_FAULT only in the homing state
            rig.zero()
        rig.set_bounds(*bounds_for(plan, 2.0)) # this session's gimbal box, once, before ENABLE
        rig.enable()
        for psi, theta in plan:                # stream at the control rate (100 Hz)
            rig.send_setpoint(psi, theta)      # non-blocking; refusals raise on the next call
            time.sleep(0.01)
            tm = rig.telemetry()               # latest Telemetry sample
    # leaving the block disables the motors and closes the connection (also on exceptions)

Conventions (all back-ends):

* Angles are degrees; ψ = outer gimbal (about Z), θ = inner gimbal (about X), φ = platform yaw.
* :meth:`Rig.send_setpoint` semantics: the firmware ramps its commanded position linearly from
  where it is now to the new target over ``duration_s`` (default: the stream period
  ``1/info.setpoint_rate_hz`` = 10 ms), i.e. the host streams samples of a trajectory at the
  control rate and the firmware interpolates between them at 1 kHz, its command limited to
  ``info.max_velocity_dps`` and ``info.max_acceleration_dps2``. A setpoint outside the
  firmware's position limits or this session's bounds (:meth:`Rig.set_bounds`), or one that
  would need more than its velocity limit over ``duration_s``, is refused by the firmware (NACK)
  and never followed (protocol 2, hil/PROTOCOL.md).
* Faults are latched by the firmware (motors off) until :meth:`Rig.clear_fault`.
* Every failure of the rig (no connection, handshake/version mismatch, a NACK, a fault, a
  timeout) raises :class:`RigError`, a :class:`ankle_ocp.errors.SolverFailure` (exit code 3),
  with a message saying what was tried.
"""
from __future__ import annotations

import abc
import collections
import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ankle_ocp.errors import SolverFailure
from ankle_ocp.faults import fault_names

class RigError(SolverFailure):
    """The rig failed or refused (exit code 3). The message says what was tried."""


class RigBusy(RigError):
    """The rig's link is held by another process (the port lock): one driver at a time."""


class RigVersionMismatch(RigError):
    """The firmware speaks a different protocol version than this host."""


class RigRefused(RigError):
    """The firmware answered a command with a NACK (``code``/``reason`` tell why)."""

    def __init__(self, message: str, code: int = 0, reason: str = ""):
        super().__init__(message)
        self.code = code
        self.reason = reason


#: the simulated back-ends' hidden patient when none is given: (θz, θy, φz, φy) deg, rig frame
#: (the emulator's plant has the same default, hil/emulator/ankle_emu.c)
DEFAULT_SIM_AXES = (10.0, 79.0, 42.0, 22.0)


# --------------------------------------------------------------------------------------------
# Plain data
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FirmwareInfo:
    """What the handshake told us about the device."""

    protocol_version: int
    firmware_version: str                       #: e.g. "0.1.0"
    counts_per_rev: tuple[int, int, int] = (1440, 1440, 4096)   #: ψ, θ, φ encoders (×4)
    control_rate_hz: int = 1000                 #: firmware control loop
    setpoint_rate_hz: int = 100                 #: nominal host stream rate (default ramp 1/rate)
    limit_deg: tuple[tuple[float, float], tuple[float, float]] = ((-40.0, 40.0), (-40.0, 40.0))
    max_velocity_dps: tuple[float, float] = (45.0, 45.0)
    max_acceleration_dps2: tuple[float, float] = (180.0, 180.0)   #: of the firmware's command
    backend: str = ""                           #: "sim", "emulator", "serial:/dev/ttyACM0"
    session: int = 0                            #: this session's number (sessions since the board's reset)
    current_ceiling_a: float = 1.5              #: the highest per-session current limit the firmware accepts


@dataclass(frozen=True)
class Telemetry:
    """One telemetry sample (the firmware sends these at 100 Hz by default)."""

    seq: int                 #: firmware sequence number of the telemetry frame (wraps at 256)
    t_s: float               #: firmware clock (millis()/1000)
    psi_deg: float           #: measured outer gimbal
    theta_deg: float         #: measured inner gimbal
    phi_deg: float           #: measured platform yaw (passive)
    psi_cmd_deg: float       #: commanded (interpolated) outer gimbal at this instant
    theta_cmd_deg: float     #: commanded (interpolated) inner gimbal
    duty: tuple[float, float]   #: signed motor drive, -1..1 (ψ, θ)
    fault: int               #: latched fault bits (see FAULT_*)
    enabled: bool            #: motors enabled (and no fault)
    loop_count: int = 0      #: firmware control-loop iterations (1 kHz), wraps at 2**32
    counts: tuple[int, int, int] = (0, 0, 0)   #: raw encoder counts ψ, θ, φ
    host_time_s: float = 0.0 #: when the host received it, on its scheduling clock (hil.stream.rig_clock)
    fault_names: tuple[str, ...] = field(default=())
    zeroed: bool = False     #: a ZERO was accepted since the board's last reset (else the counts are the power-up ones)
    current_a: tuple[float, float] = (0.0, 0.0)   #: each motor's current (the firmware's estimate, A, ≥ 0)
    backoff: bool = False    #: the firmware is backing a gimbal off after an overload (then latches it)

    def __post_init__(self):
        if not self.fault_names and self.fault:
            object.__setattr__(self, "fault_names", fault_names(self.fault))


@dataclass(frozen=True)
class RigStatus:
    """Counters of the firmware's frame parser (STATUS reply)."""

    frames_ok: int = 0
    bad_crc: int = 0
    bad_cobs: int = 0
    truncated: int = 0
    unknown_type: int = 0
    bad_length: int = 0
    oversize: int = 0
    nacks: int = 0
    setpoints_refused: int = 0
    fault: int = 0
    bad_token: int = 0       #: frames refused: not this session's token (a second sender)
    stale_seq: int = 0       #: frames refused: seq not greater than the last accepted (replay)
    hello_busy: int = 0      #: HELLOs ignored because the motors were enabled
    max_tick_us: int = 0     #: longest 1 kHz control tick since reset, µs, interrupts included
    mean_tick_us: int = 0    #: mean control tick over the last 1024 ticks, µs (the loop's budget is 1000)


class TelemetryHistory:
    """Telemetry as it arrives: a bounded history, a running count, and what is new since the
    last :meth:`drain` (so a run log gets every sample, not just the latest). Not thread-safe by
    itself: back-ends call it under their own lock."""

    def __init__(self, maxlen: int = 20000):
        self._buf: "collections.deque[Telemetry]" = collections.deque(maxlen=maxlen)
        self.count = 0
        self._drained = 0

    def append(self, tm: Telemetry) -> None:
        self._buf.append(tm)
        self.count += 1

    def drain(self) -> list[Telemetry]:
        new = self.count - self._drained
        self._drained = self.count
        if new <= 0:
            return []
        hist = list(self._buf)
        return hist[-min(new, len(hist)):]


# --------------------------------------------------------------------------------------------
# The interface
# --------------------------------------------------------------------------------------------
class Rig(abc.ABC):
    """Abstract rig. One method per command; all angles in degrees.

    Back-ends implement the abstract methods; the helpers (:meth:`move_to`,
    :meth:`next_telemetry`, context manager) are shared.
    """

    #: set by connect()
    info: FirmwareInfo | None = None

    # ---- lifecycle -------------------------------------------------------------------------
    @abc.abstractmethod
    def connect(self) -> FirmwareInfo:
        """Open the link and do the version handshake; return (and store in ``self.info``) the
        firmware's description. Raises RigVersionMismatch on a protocol version mismatch."""

    def handshake(self) -> FirmwareInfo:
        """A new session on an open link (a new HELLO: new token, bounds and homing cleared in the
        firmware; ignored while the motors are enabled). Back-ends with a link override it."""
        return self.connect()

    @abc.abstractmethod
    def close(self) -> None:
        """Stop the motors (best effort) and release the link. Idempotent."""

    def __enter__(self) -> "Rig":
        if self.info is None:
            self.connect()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is not None:
                self.estop()
            else:
                self.disable()
        except Exception:
            pass
        finally:
            self.close()

    # ---- commands --------------------------------------------------------------------------
    @abc.abstractmethod
    def enable(self) -> None:
        """Enable the motors (the commanded position starts at the measured one). Raises
        RigRefused while a fault is latched."""

    @abc.abstractmethod
    def disable(self) -> None:
        """Motors off (not a fault)."""

    @abc.abstractmethod
    def zero(self) -> None:
        """Set all three encoder counts to zero at the current pose (only while disabled)."""

    @abc.abstractmethod
    def send_setpoint(self, psi_deg: float, theta_deg: float,
                      duration_s: float | None = None) -> None:
        """Stream one setpoint (see the module docstring for the ramp semantics). Does not wait;
        if the firmware refused an earlier setpoint, this raises RigRefused."""

    @abc.abstractmethod
    def telemetry(self, timeout_s: float = 1.0) -> Telemetry:
        """Latest telemetry sample (waits up to ``timeout_s`` for the first one)."""

    @abc.abstractmethod
    def estop(self) -> None:
        """Emergency stop: motors off, fault latched until clear_fault()."""

    @abc.abstractmethod
    def clear_fault(self) -> None:
        """Clear latched faults (refused while the cause persists, e.g. stop button open)."""

    # ---- session (protocol 2) -------------------------------------------------------------
    def set_bounds(self, psi_deg: tuple[float, float], theta_deg: tuple[float, float],
                   current_limit_a: Sequence[float] | None = None) -> None:
        """This session's gimbal box and each motor's current limit (A, default
        :data:`DEFAULT_CURRENT_LIMIT_A`), once per session and before ENABLE (see
        :func:`bounds_for`). The firmware refuses a box wider than its compiled limits or a limit
        above its ceiling, refuses setpoints outside the box, latches a fault if a gimbal is
        measured outside it, and backs a gimbal off when its motor is held at the limit."""
        raise RigError(f"{type(self).__name__} does not support session bounds")

    def home_begin(self) -> None:
        """Enter the homing state (motors disabled): ZERO and CLEAR_FAULT are accepted only there."""
        raise RigError(f"{type(self).__name__} does not support the homing state")

    def home_end(self) -> None:
        """Leave the homing state (ENABLE is refused inside it)."""
        raise RigError(f"{type(self).__name__} does not support the homing state")

    @contextlib.contextmanager
    def homing(self):
        """``with rig.homing(): rig.clear_fault(); rig.zero()`` -- HOME_BEGIN ... HOME_END."""
        self.home_begin()
        try:
            yield self
        finally:
            self.home_end()

    # ---- optional commands (defaults are fine for the in-process sim) ------------------------
    def heartbeat(self) -> None:
        """Keep the communication watchdog fed while not streaming setpoints."""

    def set_telemetry_rate(self, hz: int) -> None:
        """Change the telemetry rate (10..200 Hz)."""

    def status(self) -> RigStatus:
        """Parser counters of the firmware."""
        return RigStatus()

    def drain_telemetry(self) -> list[Telemetry]:
        """All telemetry samples received since the previous call, oldest first (for logging
        every sample of a run). Back-ends without a history return the latest sample only."""
        return [self.telemetry()]

    def next_telemetry(self, timeout_s: float = 1.0) -> Telemetry:
        """Wait for a telemetry sample newer than the latest one seen at call time."""
        t0 = time.monotonic()
        last = self.telemetry(timeout_s)
        while True:
            tm = self.telemetry(timeout_s)
            if tm.host_time_s != last.host_time_s or tm.t_s != last.t_s:
                return tm
            if time.monotonic() - t0 > timeout_s:
                raise RigError(f"no new telemetry within {timeout_s:.2f} s")
            time.sleep(0.001)

    def move_to(self, psi_deg: float, theta_deg: float, speed_dps: float = 20.0,
                settle_tol_deg: float = 0.5, timeout_s: float = 10.0) -> Telemetry:
        """Ramp the setpoint from the current command to (psi, theta) at ``speed_dps`` by
        streaming setpoints at the setpoint rate, then wait until the measured angles are within
        ``settle_tol_deg``. Motors must be enabled. Returns the final telemetry."""
        rate = (self.info.setpoint_rate_hz if self.info else 100) or 100
        dt = 1.0 / rate
        tm = self.telemetry()
        p0, t0 = tm.psi_cmd_deg, tm.theta_cmd_deg
        dist = max(abs(psi_deg - p0), abs(theta_deg - t0))
        n = max(1, int(math.ceil(dist / max(speed_dps, 1e-3) / dt)))
        clock = getattr(self, "clock", None)
        start = clock.now() if clock else time.monotonic()
        for k in range(1, n + 1):
            s = k / n
            self.send_setpoint(p0 + s * (psi_deg - p0), t0 + s * (theta_deg - t0), dt)
            (clock.sleep_until if clock else _sleep_until)(start + k * dt)
        deadline = time.monotonic() + timeout_s
        while True:
            tm = self.telemetry()
            if tm.fault:
                raise RigError(f"fault while moving to ({psi_deg:.2f}, {theta_deg:.2f}) deg: "
                               f"{', '.join(tm.fault_names)}")
            if (abs(tm.psi_deg - psi_deg) <= settle_tol_deg
                    and abs(tm.theta_deg - theta_deg) <= settle_tol_deg):
                return tm
            if time.monotonic() > deadline:
                raise RigError(f"did not settle at ({psi_deg:.2f}, {theta_deg:.2f}) deg within "
                               f"{timeout_s:.1f} s (at {tm.psi_deg:.2f}, {tm.theta_deg:.2f})")
            self.heartbeat()
            time.sleep(dt)

#: margin the host adds around a plan's / pattern's own gimbal box for SET_BOUNDS
BOUNDS_MARGIN_DEG = 2.0
#: each motor's current limit the host sends with the bounds unless told otherwise (A): the
#: free-motion current (friction, inertia, the servo's transients) stays below it with margin,
#: a foot resisting past its ROM does not (docs/safety.md H30, benchmarks/current_limit.py)
DEFAULT_CURRENT_LIMIT_A = 0.8


def limit_ma(current_limit_a: Sequence[float] | float | None) -> tuple[int, int]:
    """Current limits (A; one for both motors, a pair, or None for the default) as SET_BOUNDS's
    mA. A limit that is not a positive finite number is refused here (RigError); one above the
    firmware's ceiling is refused by the firmware."""
    v = DEFAULT_CURRENT_LIMIT_A if current_limit_a is None else current_limit_a
    pair = (v, v) if np.ndim(v) == 0 else tuple(v)
    if len(pair) != 2:
        raise RigError(f"current limit: one value or one per motor (psi, theta), got {current_limit_a!r}")
    out = []
    for x in pair:
        x = float(x)
        if not (math.isfinite(x) and x > 0):
            raise RigError(f"current limit must be a positive number of amperes, got {x!r}")
        out.append(min(65535, int(round(x * 1000.0))))
    return out[0], out[1]


def bounds_for(gimbal_deg, margin_deg: float = BOUNDS_MARGIN_DEG,
               clip: Sequence[Sequence[float]] | None = None
               ) -> tuple[tuple[float, float], tuple[float, float]]:
    """The session bounds for a motion: the (ψ, θ) box of ``gimbal_deg`` ((n, >=2) degrees: the
    plan or pattern, plus the poses it starts and ends at) widened by ``margin_deg``, clipped to
    ``clip`` ((ψ lo, hi), (θ lo, hi), e.g. ``rig.info.limit_deg``). Returns ((ψ lo, hi), (θ lo, hi))."""
    g = np.asarray(gimbal_deg, float).reshape(-1, np.shape(gimbal_deg)[-1] if np.ndim(gimbal_deg) > 1 else 2)
    if len(g) == 0 or g.shape[1] < 2 or not np.isfinite(g[:, :2]).all():
        raise RigError("bounds_for needs finite (psi, theta) poses")
    out = []
    for i in (0, 1):
        lo, hi = float(g[:, i].min()) - margin_deg, float(g[:, i].max()) + margin_deg
        if clip is not None:
            lo, hi = max(lo, float(clip[i][0])), min(hi, float(clip[i][1]))
        out.append((lo, hi))
    return out[0], out[1]


#: ENABLE calibrates the current sense on the last 32 ms at rest: right after the motors stopped it
#: is refused (NACK sense) until they have been off that long; the host retries for this long
CALIBRATION_WAIT_S = 0.15


def wait_calibrated(enable: Callable[[], None], sleep: Callable[[float], None]) -> None:
    """``enable()``, retried for up to :data:`CALIBRATION_WAIT_S` while the firmware refuses it
    with ``sense`` (the reading at rest not yet taken); a sense still out of range then raises."""
    waited = 0.0
    while True:
        try:
            enable()
            return
        except RigRefused as exc:
            if exc.reason != "sense" or waited >= CALIBRATION_WAIT_S:
                raise
        sleep(0.02)
        waited += 0.02


def bounds_cdeg(r: tuple[float, float]) -> tuple[int, int]:
    """(lo, hi) degrees -> centi-degrees rounded outwards (the box never shrinks)."""
    lo, hi = float(r[0]), float(r[1])
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise RigError(f"bounds must be finite, got {r!r}")
    return int(math.floor(lo * 100.0 + 1e-9)), int(math.ceil(hi * 100.0 - 1e-9))


def _sleep_until(t: float) -> None:
    d = t - time.monotonic()
    if d > 0:
        time.sleep(d)
