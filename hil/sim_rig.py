"""The in-process digital twin as a :class:`~hil.base.Rig` back-end (``--rig sim``).

``SimRig(sim_axes=(10, 79, 42, 22))`` simulates what :class:`~hil.emulator_rig.EmulatorRig` runs
under simavr, without the AVR. It composes three parts (:mod:`hil.twin`):

* the firmware (:class:`hil.twin.firmware.Firmware`): the 1 kHz loop and protocol-2 state machine
  of hil/firmware/ankle_rig with its integer semantics (command limiter, session bounds, homing,
  sessions, NACKs, latched faults);
* the plant (:class:`hil.twin.plant.Plant`): motors, worm gears, backlash, encoders and the
  hidden patient's foot closing the chain;
* the clock (:class:`hil.twin.clock.Clock`): simulated time and the events on it.

This module is the host's side of the link: commands become frames of this host's session
(token, next seq), a refused setpoint raises :class:`RigRefused` on the *next*
``send_setpoint`` (or at once with ``wait=True``) as with the serial back-end, and telemetry is
kept as it arrives. :meth:`send_raw` feeds wire frames of a second sender to the firmware.

Time: ``realtime=True`` runs the 1 kHz loop in a background thread against the wall clock (like
the emulator); ``realtime=False`` advances simulated time only when asked, through :attr:`clock`
(``rig.clock.sleep_until(t)``, ``rig.clock.now()``) or :meth:`advance`, so tests run much faster
than real time. Host code that schedules through :func:`hil.stream.rig_clock` works with both.

Test hooks (same names as EmulatorRig where they exist): :meth:`set_button`, :meth:`block`,
:meth:`link`, :meth:`truth`, and :meth:`at` to run a callback at a simulated time (e.g. press the
stop button, or :meth:`interrupt` to deliver a Ctrl-C to the main thread).
"""
from __future__ import annotations

import _thread
import math
import random
import threading
import time
from typing import Callable, Sequence

from ankle_ocp.faults import FAULT_ESTOP, fault_names
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from hil.base import (DEFAULT_SIM_AXES, FirmwareInfo, Rig, RigError, RigRefused, RigStatus, RigVersionMismatch, Telemetry, TelemetryHistory,
                      bounds_cdeg, limit_ma, wait_calibrated)
from hil import protocol as P
from hil.protocol import NACK_TEXT
from hil.twin.clock import Clock, HostClock, WallClockDriver
from hil.twin import firmware as F
from hil.twin.firmware import AMAX_COUNTS_S2, AMAX_Q16, VMAX_Q16, command_step  # noqa: F401  (the twin's limiter, for its users)
from hil.twin.plant import GEAR, Plant

PROTOCOL_VERSION = F.PROTOCOL_VERSION
FIRMWARE_VERSION = F.FIRMWARE_VERSION


class SimRig(Rig):
    """Rig back-end: the digital twin with motor dynamics and the firmware's semantics.

    ``seed=None`` (default) is the nominal twin: deterministic, every motor with the nominal
    parameters. An integer ``seed`` draws the unit-to-unit spread a real rig has, so repeated
    acquisitions differ the way real ones do (what a Monte-Carlo of the reported uncertainty needs;
    without it the gimbals rest at exactly the same sub-count positions every run):

    * each worm gear's Coulomb friction, ±15 % uniform about the nominal (units differ, and it
      sets how far a motor coasts after the firmware switches it off in position);
    * where each motor sits inside the gear backlash at start: uniform over the play
      (``backlash_deg`` > 0 only).

    Deliberately *not* drawn: a sub-count start pose. ZERO takes the pose the rig is in as the
    reference of all three encoders, so a start off neutral is a calibration error of the set-up
    (the platform yaw, zeroed where the foot then rests, would be off by whole counts), not an
    acquisition error; ``start_deg`` sets one on purpose (the counts start at 0 wherever the twin
    is made, as the firmware's do at power-up: a twin made where another stood is that rig reset).

    ``platform_lag_s`` (default 0) delays the platform yaw encoder (see :mod:`hil.twin.plant`):
    settled (stop-and-go) samples do not see it; samples taken while moving (``acquire
    --continuous``) do, and ``identify`` estimates it.

    ``foot_rom`` (a :class:`~ankle_ocp.rom.Rom`) is the hidden foot's range of motion: beyond it
    the foot resists, steeply, until the motors stall (see :mod:`hil.twin.plant`). ``None``
    (default) models no ROM. Either way a pose the foot cannot take at all stops the gimbals, and
    the firmware's stall check then latches ``stall_psi`` / ``stall_theta`` as it would on the rig.

    Quantisation, backlash and the servo's dead band remain its only measurement errors."""

    backend_name = "sim"

    def __init__(self, sim_axes: Sequence[float] | None = None, backlash_deg: float = 0.0, seed: int | None = None,
                 realtime: bool = True, side: str = "right", protocol_version: int = PROTOCOL_VERSION,
                 start_deg: tuple[float, float] = (0.0, 0.0), telemetry_rate_hz: int = F.TELEMETRY_RATE_HZ,
                 reply_timeout_s: float = 0.5, platform_lag_s: float = 0.0, foot_rom: Rom | None = None):
        self.sim_axes = tuple(float(x) for x in (sim_axes if sim_axes is not None else DEFAULT_SIM_AXES))
        if len(self.sim_axes) != 4:
            raise RigError(f"sim_axes needs 4 angles (TZ, TY, PZ, PY), got {sim_axes!r}")
        self.backlash_deg = float(backlash_deg)
        self.side = side                      #: the simulated foot
        self.platform_lag_s = float(platform_lag_s)
        if not (math.isfinite(self.platform_lag_s) and 0.0 <= self.platform_lag_s <= 1.0):
            raise RigError(f"platform_lag_s must be in [0, 1] s, got {platform_lag_s!r}")
        self.seed = None if seed is None else int(seed)
        self.realtime = bool(realtime)
        self.protocol_version = int(protocol_version)
        self.reply_timeout_s = reply_timeout_s
        self.info: FirmwareInfo | None = None
        self.plant = Plant(PatientModel(*self.sim_axes, side=side), F.CPR, self.backlash_deg, self.seed,
                           start_deg, self.platform_lag_s, foot_rom)
        self.firmware = F.Firmware(self.plant.count, lambda i: self.plant.gimbals[i].adc)
        self.firmware.tele_period_ms = max(1, 1000 // int(telemetry_rate_hz))
        self._ax = self.plant.gimbals
        self._clock = Clock(F.CONTROL_RATE_HZ)
        self.clock = None if self.realtime else HostClock(self)
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._driver = WallClockDriver(self._clock, self._lock, self._cv, self._tick_and_events)
        # the host's side of the link
        self._connected = False
        self.link_up = True
        self._host_seq = 0                    # seq of this host's frames (the legitimate session)
        self.token = 0
        self._latest: Telemetry | None = None
        self._history = TelemetryHistory(20000)
        self._refused: list[str] = []
        self._late: tuple[random.Random, float, float] | None = None   # late_setpoints()
        self._late_until = 0.0

    # ---- the firmware's state, as the tests look at it ---------------------------------------
    @property
    def fault(self) -> int:
        return self.firmware.fault

    @property
    def enabled(self) -> bool:
        return self.firmware.enabled

    @property
    def button_open(self) -> bool:
        return self.firmware.button_open

    @property
    def session_no(self) -> int:
        return self.firmware.session_no

    # ---- time ----------------------------------------------------------------------------
    @property
    def sim_time(self) -> float:
        """Simulated time since construction, s (1 ms resolution)."""
        return self._clock.time

    def advance(self, dt_s: float) -> None:
        """Non-real-time only: run the simulation for ``dt_s`` seconds."""
        self.advance_to(self.sim_time + dt_s)

    def advance_to(self, t_s: float) -> None:
        if self.realtime:
            self._driver.wait_until(t_s)
            return
        for _ in range(self._clock.ticks_until(t_s)):
            self._tick_and_events()

    def step(self, n: int = 1) -> None:
        """Non-real-time only: run ``n`` control ticks (1 ms each)."""
        for _ in range(n):
            self._tick_and_events()

    def _host_time(self) -> float:
        return self._driver.wall0 + self.sim_time if self.realtime else self.sim_time

    def at(self, t_s: float, fn: Callable[["SimRig"], None]) -> None:
        """Call ``fn(rig)`` once simulated time reaches ``t_s`` (test hook). In real-time mode it
        runs in the simulation thread; use :meth:`interrupt` to deliver a Ctrl-C to the host."""
        with self._lock:
            self._clock.at(t_s, fn)

    def after(self, dt_s: float, fn: Callable[["SimRig"], None]) -> None:
        self.at(self.sim_time + dt_s, fn)

    def interrupt(self) -> None:
        """Deliver a KeyboardInterrupt to the host (main thread), as a Ctrl-C would."""
        if self.realtime:
            _thread.interrupt_main()
        else:
            raise KeyboardInterrupt

    # ---- one 1 kHz tick: firmware, then plant, then (when due) a telemetry frame ---------------
    def _tick_and_events(self) -> None:
        self._tick()
        for fn in self._clock.due():
            fn(self)

    def _tick(self) -> None:
        self._clock.ticks += 1
        due = self.firmware.control_tick()
        self.plant.step(self.firmware.duties, 1.0 / F.CONTROL_RATE_HZ)
        if due:
            self.plant.sample(self.sim_time)
            self._emit_telemetry()

    def _emit_telemetry(self) -> None:
        if not self.link_up or not self._connected:
            return
        tm = self.firmware.telemetry(self._host_time())
        self._latest = tm
        self._history.append(tm)

    # ---- host side: link --------------------------------------------------------------------
    def _check_thread(self) -> None:
        if self._driver.error is not None:
            exc, self._driver.error = self._driver.error, None
            raise RigError(f"the simulation thread failed: {exc!r}")

    def _rx(self, what: str) -> None:
        """A frame of this host's session reaches the firmware (or is lost with the link): it
        carries the token and the next seq, so it passes the session checks -- unless another
        sender's HELLO (:meth:`send_raw`) started a new session meanwhile."""
        self._check_thread()
        if not self._connected:
            raise RigError("sim rig is not connected (call connect() first)")
        if not self.link_up:
            raise RigError(f"no reply from the sim rig to {what} within {self.reply_timeout_s:.2f} s "
                           "(link lost)")
        self._host_seq += 1
        verdict = self.firmware.accept(P.Message(0, self._host_seq, b"", self.token))
        if verdict != "ok":
            raise RigError(f"no reply from the sim rig to {what}: the firmware refused the frame ({verdict}; "
                           f"another sender started a new session on the port)")

    def _refusal(self, what: str, reason: str) -> RigRefused:
        self.firmware.nacks += 1
        extra = f" (faults: {', '.join(fault_names(self.fault))})" if self.fault else ""
        return RigRefused(f"rig refused {what}: {reason} -- {NACK_TEXT[reason]}{extra}",
                          code=F.NACK[reason], reason=reason)

    def _command(self, type_: int, body: bytes = b"", what: str = "") -> None:
        """A request of this host's session: frame in, handler, NACK -> RigRefused."""
        what = what or P.TYPE_NAMES.get(type_, hex(type_))
        with self._lock:
            self._rx(what)
            reason = self.firmware.handle(type_, body)
            if reason is not None:
                raise self._refusal(what, reason)

    def send_raw(self, data: bytes) -> None:
        """Wire bytes from another sender on the port (tests): decoded like the firmware's parser
        and put through the same session checks -- a frame without this session's token or with
        a stale seq is ignored and counted (an ESTOP is carried out anyway), a HELLO while the
        motors are enabled is ignored; what passes is carried out (its reply goes nowhere)."""
        with self._lock:
            if self.link_up:
                self.firmware.receive_wire(data)

    def connect(self) -> FirmwareInfo:
        with self._lock:
            self._check_thread()
            if self.protocol_version != PROTOCOL_VERSION:
                raise RigVersionMismatch(
                    f"protocol version mismatch on sim: firmware {FIRMWARE_VERSION} speaks protocol "
                    f"{PROTOCOL_VERSION}, this host speaks protocol {self.protocol_version}")
            if not self.link_up:
                raise RigError("no HELLO_REPLY from the sim rig (link lost)")
            self._connected = True
            if self.firmware.hello(self.protocol_version) is None:
                self._connected = False
                raise RigError("no HELLO_REPLY from the sim rig: its motors are enabled by another session")
            self.token = self.firmware.session.token
            self._host_seq = 0
            self.firmware.frames_ok += 1
            deg = [360.0 / c for c in F.CPR]
            self.info = FirmwareInfo(
                protocol_version=PROTOCOL_VERSION, firmware_version=FIRMWARE_VERSION, counts_per_rev=F.CPR,
                control_rate_hz=F.CONTROL_RATE_HZ, setpoint_rate_hz=F.SETPOINT_RATE_HZ,
                limit_deg=((F.LIMIT_MIN_COUNTS * deg[0], F.LIMIT_MAX_COUNTS * deg[0]),
                           (F.LIMIT_MIN_COUNTS * deg[1], F.LIMIT_MAX_COUNTS * deg[1])),
                max_velocity_dps=(F.VMAX_COUNTS_S * deg[0], F.VMAX_COUNTS_S * deg[1]),
                max_acceleration_dps2=(F.AMAX_COUNTS_S2 * deg[0], F.AMAX_COUNTS_S2 * deg[1]),
                backend="sim" + ("" if self.realtime else ":fast"), session=self.firmware.session_no,
                current_ceiling_a=F.CURRENT_CEILING_MA / 1000.0)
            self._emit_telemetry()
        if self.realtime and not self._driver.running:
            self._driver.start()
        return self.info

    def close(self) -> None:
        with self._lock:
            if self._connected and self.link_up and self.firmware.session.token == self.token:
                self.firmware.disable_motors()
        self._driver.stop()
        with self._lock:
            self._connected = False
            self.info = None

    # ---- commands ----------------------------------------------------------------------------
    def enable(self) -> None:
        with self._lock:
            self._refused.clear()
        wait_calibrated(lambda: self._command(P.ENABLE), self.clock.sleep if self.clock else time.sleep)

    def disable(self) -> None:
        self._command(P.DISABLE)

    def zero(self) -> None:
        self._command(P.ZERO)

    def home_begin(self) -> None:
        self._command(P.HOME_BEGIN)

    def home_end(self) -> None:
        self._command(P.HOME_END)

    def set_bounds(self, psi_deg: tuple[float, float], theta_deg: tuple[float, float],
                   current_limit_a: Sequence[float] | float | None = None) -> None:
        p, t, lim = bounds_cdeg(psi_deg), bounds_cdeg(theta_deg), limit_ma(current_limit_a)
        self._command(P.SET_BOUNDS, P.bounds_body(p, t, lim),
                      what=f"SET_BOUNDS psi [{p[0] / 100:g}, {p[1] / 100:g}] theta [{t[0] / 100:g}, {t[1] / 100:g}] deg, "
                           f"current limits {lim[0] / 1000:g} / {lim[1] / 1000:g} A")

    def send_setpoint(self, psi_deg: float, theta_deg: float, duration_s: float | None = None,
                      wait: bool = False) -> None:
        if self._late is not None and not wait:
            rng, mean_s, cap_s = self._late
            d = min(rng.expovariate(1.0 / mean_s), cap_s) if rng.random() < 0.5 else 0.0
            when = self._late_until = max(self._late_until, self.sim_time + d)       # in order
            if when > self.sim_time + 1e-9:
                self.at(when, lambda r: r._send_setpoint(psi_deg, theta_deg, duration_s, False))
                return
        self._send_setpoint(psi_deg, theta_deg, duration_s, wait)

    def _send_setpoint(self, psi_deg: float, theta_deg: float, duration_s: float | None, wait: bool) -> None:
        with self._lock:
            if self._refused:
                code = self._refused.pop(0)
                self._refused.clear()
                raise RigRefused(f"rig refused a setpoint: {code} -- {NACK_TEXT[code]}", reason=code)
            dur = 0 if duration_s is None else int(round(duration_s * 1000.0))
            if not 0 <= dur <= F.SETPOINT_MAX_MS:
                raise RigError(f"setpoint duration {duration_s} s outside 0..60 s")
            self._check_thread()
            if not self._connected:
                raise RigError("sim rig is not connected (call connect() first)")
            if not self.link_up:
                return                                # lost on the wire
            what = f"SETPOINT ({psi_deg:.2f}, {theta_deg:.2f}) deg"
            self._rx(what)
            reason = self.firmware.handle(P.SETPOINT, P.setpoint_body(int(round(psi_deg * 100.0)),
                                                                      int(round(theta_deg * 100.0)), dur))
            if reason is not None:
                if wait:
                    raise self._refusal(what, reason)
                self.firmware.nacks += 1
                self._refused.append(reason)

    def telemetry(self, timeout_s: float = 1.0) -> Telemetry:
        self._check_thread()
        with self._lock:
            if self._latest is None:
                raise RigError("no telemetry from the sim rig (not connected)")
            return self._latest

    def next_telemetry(self, timeout_s: float = 1.0) -> Telemetry:
        self._check_thread()
        if not self.realtime:
            n0 = self._history.count
            end = self.sim_time + timeout_s
            while self._history.count == n0:
                if self.sim_time >= end:
                    raise RigError(f"no new telemetry from the sim rig within {timeout_s:.2f} s")
                self.step()
            return self._latest
        deadline = time.monotonic() + timeout_s
        with self._cv:
            n0 = self._history.count
            while self._history.count == n0:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RigError(f"no new telemetry from the sim rig within {timeout_s:.2f} s")
                self._cv.wait(left)
            return self._latest

    def drain_telemetry(self) -> list[Telemetry]:
        with self._lock:
            return self._history.drain()

    def estop(self) -> None:
        with self._lock:
            self.firmware.latch(FAULT_ESTOP)          # carried out whatever the session
        self._command(P.ESTOP)

    def clear_fault(self) -> None:
        self._command(P.CLEAR_FAULT)

    def heartbeat(self) -> None:
        with self._lock:
            if self._connected and self.link_up:
                try:
                    self._rx("HEARTBEAT")
                except RigError:
                    pass                              # refused (session taken over): not fed

    def set_telemetry_rate(self, hz: int) -> None:
        self._command(P.SET_TELEMETRY_RATE, P.struct.pack("<H", int(hz)), what=f"SET_TELEMETRY_RATE {hz}")

    def status(self) -> RigStatus:
        with self._lock:
            self._rx("GET_STATUS")
            fw = self.firmware
            return RigStatus(frames_ok=fw.frames_ok, nacks=fw.nacks, setpoints_refused=fw.refused_count,
                             fault=fw.fault, bad_token=fw.bad_token, stale_seq=fw.stale_seq,
                             hello_busy=fw.hello_busy)

    def move_to(self, psi_deg: float, theta_deg: float, speed_dps: float = 20.0,
                settle_tol_deg: float = 0.5, timeout_s: float = 10.0) -> Telemetry:
        if self.realtime:
            return super().move_to(psi_deg, theta_deg, speed_dps, settle_tol_deg, timeout_s)
        dt = 1.0 / F.SETPOINT_RATE_HZ
        tm = self.telemetry()
        p0, t0 = tm.psi_cmd_deg, tm.theta_cmd_deg
        dist = max(abs(psi_deg - p0), abs(theta_deg - t0))
        n = max(1, int(math.ceil(dist / max(speed_dps, 1e-3) / dt)))
        start = self.sim_time
        for k in range(1, n + 1):
            s = k / n
            self.send_setpoint(p0 + s * (psi_deg - p0), t0 + s * (theta_deg - t0), dt)
            self.advance_to(start + k * dt)
        end = self.sim_time + timeout_s
        while True:
            tm = self.telemetry()
            if tm.fault:
                raise RigError(f"fault while moving to ({psi_deg:.2f}, {theta_deg:.2f}) deg: "
                               f"{', '.join(tm.fault_names)}")
            if abs(tm.psi_deg - psi_deg) <= settle_tol_deg and abs(tm.theta_deg - theta_deg) <= settle_tol_deg:
                return tm
            if self.sim_time > end:
                raise RigError(f"did not settle at ({psi_deg:.2f}, {theta_deg:.2f}) deg within "
                               f"{timeout_s:.1f} s (at {tm.psi_deg:.2f}, {tm.theta_deg:.2f})")
            self.heartbeat()
            self.advance(dt)

    # ---- test hooks (ground truth) -------------------------------------------------------------
    def set_button(self, open_: bool) -> None:
        """Patient stop button: ``True`` = open (pressed / wire broken) = stop."""
        with self._lock:
            self.firmware.button_open = bool(open_)

    def block(self, axis: str, on: bool = True) -> None:
        """Jam the ``psi`` or ``theta`` gimbal mechanically (stall test)."""
        if axis not in ("psi", "theta"):
            raise RigError(f"block: axis must be psi or theta, got {axis!r}")
        with self._lock:
            self._ax[0 if axis == "psi" else 1].blocked = bool(on)

    def shift_encoder(self, axis: str, deg: float) -> None:
        """Offset one encoder's reading by ``deg`` (a slipped coupling: the telemetry is off, the
        mechanism is not; on ``phi`` nothing the servo uses changes)."""
        i = ("psi", "theta", "phi").index(axis)
        with self._lock:
            self.firmware.offset[i] -= int(round(deg / 360.0 * F.CPR[i]))

    def sense(self, axis: str, mode: str = "ok", gain: float = 1.0) -> None:
        """The current sense of the ``psi`` or ``theta`` motor: ``ok``, ``open`` (a broken wire:
        reads 0), ``short`` (full scale); ``gain`` < 1 a sense that under-reads (test hook)."""
        if axis not in ("psi", "theta") or mode not in ("ok", "open", "short"):
            raise RigError(f"sense: psi|theta ok|open|short, got {axis!r} {mode!r}")
        with self._lock:
            g = self._ax[0 if axis == "psi" else 1]
            g.sense, g.sense_gain = mode, float(gain)

    def late_setpoints(self, mean_s: float, seed: int = 1, cap_s: float = 0.03) -> None:
        """From now on half of the host's setpoints reach the firmware late, by an exponential delay
        of mean ``mean_s`` (at most ``cap_s``), in order: a host that streams late and then in a burst
        (a loaded machine; the emulator's real-time host does so). Simulated time only (test hook)."""
        if self.realtime or not (0.0 < mean_s <= cap_s <= 1.0):
            raise RigError(f"late_setpoints: simulated time and 0 < mean_s <= cap_s <= 1 s, got {mean_s!r}, {cap_s!r}")
        self._late = (random.Random(seed), float(mean_s), float(cap_s))

    def load(self, axis: str, torque_nm: float) -> None:
        """A constant torque on the ``psi`` or ``theta`` gimbal (a known weight for the bring-up
        check, :func:`hil.bringup.current_check`; N m, positive pushing towards increasing angle)."""
        if axis not in ("psi", "theta"):
            raise RigError(f"load: axis must be psi or theta, got {axis!r}")
        with self._lock:
            self._ax[0 if axis == "psi" else 1].ext_nm = float(torque_nm)

    def link(self, up: bool) -> None:
        """Cut (``False``) or restore the link in both directions."""
        with self._lock:
            self.link_up = bool(up)

    def truth(self) -> dict[str, float]:
        """Ground truth: t (simulated s), psi, theta, phi, alpha, beta (deg), w_psi, w_theta (gimbal
        deg/s), v_psi, v_theta (V), duty_psi, duty_theta, button, link, motor_psi, motor_theta
        (each motor's angle over the gear ratio, deg: the gimbal lags it inside the backlash),
        m_alpha, m_beta (the foot's passive moments, N m), load_psi, load_theta (their torque on
        the gimbals, N m), i_psi, i_theta (motor currents, A), backoff (the firmware backing a
        gimbal off) and stopped (ticks a gimbal was held back at a pose the foot cannot take)."""
        with self._lock:
            self.plant.update_pose()
            a0, a1 = self._ax
            d0, d1 = self.firmware.duties
            pose = self.plant.pose
            return {"t": self.sim_time, "psi": math.degrees(a0.q), "theta": math.degrees(a1.q),
                    "phi": math.degrees(self.plant.phi),
                    "alpha": pose.alpha_deg if pose else 0.0, "beta": pose.beta_deg if pose else 0.0,
                    "w_psi": math.degrees(a0.w / GEAR), "w_theta": math.degrees(a1.w / GEAR),
                    "v_psi": a0.v, "v_theta": a1.v, "duty_psi": d0 / 255.0, "duty_theta": d1 / 255.0,
                    "button": float(self.button_open), "link": float(self.link_up),
                    "motor_psi": math.degrees(a0.th / GEAR), "motor_theta": math.degrees(a1.th / GEAR),
                    "m_alpha": self.plant.moment_nm[0], "m_beta": self.plant.moment_nm[1],
                    "load_psi": self.plant.load_nm[0], "load_theta": self.plant.load_nm[1],
                    "i_psi": a0.i, "i_theta": a1.i, "backoff": float(self.firmware.backing_off),
                    "stopped": float(self.plant.stopped)}
