"""The in-process digital twin as a :class:`~hil.base.Rig` back-end (``--rig sim``).

``SimRig(sim_axes=(10, 79, 42, 22))`` simulates what :class:`~hil.emulator_rig.EmulatorRig` runs
under simavr, without the AVR: per gimbal a DC motor (12 V L298N drive, R, Ke = Kt, inertia,
viscous and Coulomb friction; the same parameters as hil/emulator/ankle_emu.c) behind a 1:548 worm
gear that is not back-drivable, optional backlash, and the firmware's 1 kHz loop re-implemented in
Python with the firmware's integer semantics (hil/firmware/ankle_rig/ankle_rig.ino, config.h):

* streamed setpoints are ramped linearly over ``duration_s`` (default 10 ms) and the command
  follows that reference limited to 45 °/s and 180 °/s² (:func:`command_step`, the firmware's
  integer arithmetic bit for bit), braking so as to stay inside the session bounds; PID + velocity
  feed-forward with conditional-integration anti-windup, output limit ±245/255;
* the protocol-2 session rules: a session per ``connect`` (token, strictly increasing seq),
  ENABLE only after :meth:`set_bounds` (once per session, within ±40°) and with the gimbals inside
  them, ZERO / CLEAR_FAULT only in the homing state (:meth:`home_begin` / :meth:`home_end`), ZERO
  not after the bounds; :meth:`send_raw` feeds wire frames of a second sender through the same
  checks (wrong token / stale seq: ignored and counted; a HELLO while enabled: ignored);
* refusals (NACK) of setpoints outside ±40° or the session bounds or faster than 45 °/s, while not
  enabled or while a fault is latched: like the serial back-end, a refused setpoint raises
  :class:`RigRefused` on the *next* ``send_setpoint`` (or at once with ``wait=True``);
* latched faults: communication watchdog (no command for 200 ms while enabled), ESTOP, patient stop
  button, stall (|duty| ≥ 200/255 for 400 ms without an encoder count), hard limit ±45°, measured
  position outside the session bounds by more than 1°;
* encoders ×4 quadrature: 1440 counts/rev on the gimbals, 4096 on the platform; the platform yaw φ
  comes from the hidden patient's ankle closing the chain (:func:`ankle_ocp.chain.solve_chain`).

Time: ``realtime=True`` runs the 1 kHz loop in a background thread against the wall clock (like
the emulator); ``realtime=False`` advances simulated time only when asked, through :attr:`clock`
(``rig.clock.sleep_until(t)``, ``rig.clock.now()``) or :meth:`advance`, so tests run much faster
than real time. Host code that schedules through :func:`hil.stream.rig_clock` works with both.

``platform_lag_s`` (default 0) delays the platform yaw encoder against the gimbal encoders: the
count in a telemetry frame is that of the yaw the platform had ``platform_lag_s`` earlier (foot and
platform compliance: the passive platform follows the gimbals late), linearly interpolated between
the 100 Hz instants the chain is solved at. Settled (stop-and-go) samples do not see it; samples
taken while moving (``acquire --continuous``) do, and ``identify`` estimates it.

Test hooks (same names as EmulatorRig where they exist): :meth:`set_button`, :meth:`block`,
:meth:`link`, :meth:`truth`, and :meth:`at` to run a callback at a simulated time (e.g. press the
stop button, or :meth:`interrupt` to deliver a Ctrl-C to the main thread).
"""
from __future__ import annotations

import _thread
import collections
import heapq
import math
import secrets
import threading
import time
from typing import Callable, Sequence

import numpy as np

from ankle_ocp.chain import ChainError, ChainModel, solve_chain
from ankle_ocp.faults import (FAULT_BOUNDS_PSI, FAULT_BOUNDS_THETA, FAULT_ESTOP, FAULT_LIMIT_PSI, FAULT_LIMIT_THETA, FAULT_STALL_PSI, FAULT_STALL_THETA,
                              FAULT_STOP_BUTTON, FAULT_WATCHDOG, fault_names)
from ankle_ocp.model import PatientModel
from hil.base import (FirmwareInfo, Rig, RigError, RigRefused, RigStatus, RigVersionMismatch, Telemetry, TelemetryHistory,
                      bounds_cdeg)
from hil import protocol as P
from hil.protocol import NACK_CODES, NACK_TEXT

PROTOCOL_VERSION = P.PROTOCOL_VERSION
FIRMWARE_VERSION = "0.2.0-sim"
DEFAULT_SIM_AXES = (10.0, 79.0, 42.0, 22.0)

# ---- firmware constants (hil/firmware/ankle_rig/config.h) ----------------------------------
CPR = (1440, 1440, 4096)
CONTROL_RATE_HZ = 1000
SETPOINT_RATE_HZ = 100
TELEMETRY_RATE_HZ = 100
LIMIT_MIN_COUNTS, LIMIT_MAX_COUNTS = -160, 160
HARD_LIMIT_COUNTS = 180
VMAX_COUNTS_S = 180
AMAX_COUNTS_S2 = 720
BOUNDS_TOL_COUNTS = 4
WATCHDOG_MS = 200
STALL_DUTY, STALL_MS = 200, 400
IN_POSITION_COUNTS = 0.5                 #: config.h: command at rest and |error| <= this -> motor off
PID_KP, PID_KI, PID_KD, PID_KFF = 30.0, 300.0, 0.15, 1.15
PID_I_LIMIT = 120.0
DUTY_MAX = 245
VEL_FILTER = 0.2
# the command limiter's constants, as the firmware computes them (counts x 65536 per tick)
VMAX_Q16 = (VMAX_COUNTS_S << 16) // CONTROL_RATE_HZ
AMAX_Q16 = (AMAX_COUNTS_S2 << 16) // (CONTROL_RATE_HZ * CONTROL_RATE_HZ)


def stop_distance(v: int) -> int:
    """stopDist(): distance (counts x 65536) the command covers moving at ``v`` this tick and then
    braking by AMAX per tick, v + (v - A) + (v - 2A) + ... (positive terms); 0 for v <= 0."""
    if v <= 0:
        return 0
    if v > 65535:                     # as the firmware (16-bit arithmetic there): never fits
        return 0xFFFFFFFF
    q = v // AMAX_Q16
    return (q + 1) * v - AMAX_Q16 * (q * (q + 1) // 2)


def command_step(cmd_q16: int, vel_q16: int, ref_q8: int, ref_prev_q8: int, lo_q8: int, hi_q8: int
                 ) -> tuple[int, int]:
    """One 1 kHz step of the firmware's command limiter (controlTick), bit for bit: returns
    (cmd_q16, vel_q16). The velocity changes by -A, 0 or +A per tick (or lands on the reference),
    |v| <= VMAX, and the command never passes the bounds (see hil/PROTOCOL.md)."""
    A = AMAX_Q16
    vref = (ref_q8 - ref_prev_q8) * 256
    err = ref_q8 * 256 - cmd_q16
    sg = -1 if err < 0 else 1
    e = abs(err)
    w = sg * (vel_q16 - vref)                     # velocity towards the reference, relative to it
    wn = w - A
    if w + A <= e and stop_distance(w + A) <= e:
        wn = w + A
    else:
        if w <= e and stop_distance(w) <= e:
            wn = w
        if w - A <= e <= w + A and e > wn and stop_distance(e) <= e:
            wn = e
    vd = max(-VMAX_Q16, min(VMAX_Q16, vref + sg * wn))
    lo, hi = lo_q8 * 256, hi_q8 * 256
    v0 = vel_q16
    if vd > 0 and stop_distance(vd) > hi - cmd_q16:
        vd = v0 if (v0 < vd and (v0 <= 0 or stop_distance(v0) <= hi - cmd_q16)) else v0 - A
    elif vd < 0 and stop_distance(-vd) > cmd_q16 - lo:
        vd = v0 if (v0 > vd and (v0 >= 0 or stop_distance(-v0) <= cmd_q16 - lo)) else v0 + A
    cmd_q16 += vd
    vel_q16 = vd
    if cmd_q16 > hi:                              # belt and braces, as the firmware (never taken)
        cmd_q16, vel_q16 = hi, 0
    if cmd_q16 < lo:
        cmd_q16, vel_q16 = lo, 0
    return cmd_q16, vel_q16


# ---- plant (hil/emulator/ankle_emu.c) ---------------------------------------------------------
VS, DROP, R_OHM, K_T = 12.0, 1.4, 4.0, 12.0 / 628.3
J_MOTOR, B_VISC, TC_COULOMB, GEAR = 2.0e-6, 1.0e-6, 4.0e-3, 548.0
PLANT_SUBSTEPS = 4                       #: plant steps per 1 ms control tick (0.25 ms each)

# NACK reasons and their wording are the firmware's (hil/protocol.py mirrors PROTOCOL.md)
NACK = {reason: code for code, reason in NACK_CODES.items()}


class SimClock:
    """Simulated time of a non-real-time :class:`SimRig`: sleeping advances the simulation."""

    realtime = False

    def __init__(self, rig: "SimRig"):
        self._rig = rig

    def now(self) -> float:
        return self._rig.sim_time

    def sleep_until(self, t: float) -> None:
        self._rig.advance_to(t)

    def sleep(self, dt: float) -> None:
        self._rig.advance_to(self._rig.sim_time + max(0.0, dt))


class _Axis:
    """Firmware state of one gimbal axis (axis_t) and its plant."""

    __slots__ = ("cmd_q16", "vel_q16", "ref_prev_q8", "ramp_start_q8", "target_q8", "ramp_len", "ramp_k", "integ", "vel",
                 "last_count", "stall_ref", "stall_ms", "duty",
                 "w", "th", "q", "blocked", "v", "tc")

    def __init__(self):
        self.cmd_q16 = self.vel_q16 = self.ref_prev_q8 = self.ramp_start_q8 = self.target_q8 = 0
        self.ramp_len = self.ramp_k = 0
        self.integ = self.vel = 0.0
        self.last_count = self.stall_ref = self.stall_ms = 0
        self.duty = 0
        self.w = self.th = self.q = 0.0   # motor rad/s, motor rad, gimbal rad
        self.v = 0.0
        self.tc = TC_COULOMB              # Coulomb friction of this worm gear, N m
        self.blocked = False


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
    acquisition error; ``start_deg`` sets one on purpose.

    Quantisation, backlash and the servo's dead band remain its only measurement errors."""

    backend_name = "sim"

    def __init__(self, sim_axes: Sequence[float] | None = None, backlash_deg: float = 0.0, seed: int | None = None,
                 realtime: bool = True, side: str = "right", protocol_version: int = PROTOCOL_VERSION,
                 start_deg: tuple[float, float] = (0.0, 0.0), telemetry_rate_hz: int = TELEMETRY_RATE_HZ,
                 reply_timeout_s: float = 0.5, platform_lag_s: float = 0.0):
        self.sim_axes = tuple(float(x) for x in (sim_axes if sim_axes is not None else DEFAULT_SIM_AXES))
        if len(self.sim_axes) != 4:
            raise RigError(f"sim_axes needs 4 angles (TZ, TY, PZ, PY), got {sim_axes!r}")
        self.backlash_deg = float(backlash_deg)
        self.platform_lag_s = float(platform_lag_s)
        if not (math.isfinite(self.platform_lag_s) and 0.0 <= self.platform_lag_s <= 1.0):
            raise RigError(f"platform_lag_s must be in [0, 1] s, got {platform_lag_s!r}")
        self.seed = None if seed is None else int(seed)
        self.realtime = bool(realtime)
        self.protocol_version = int(protocol_version)
        self.reply_timeout_s = reply_timeout_s
        self.info: FirmwareInfo | None = None
        self.clock = None if self.realtime else SimClock(self)
        patient = PatientModel(*self.sim_axes, side=side)
        self._chain = ChainModel.from_patient(patient, with_positions=False)
        self._chain_data = self._chain.create_data()
        self._pose = None
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._ax = (_Axis(), _Axis())
        self._backlash_rad = math.radians(self.backlash_deg)
        if self.seed is None:
            play_pos, fric = (0.0, 0.0), (1.0, 1.0)
        else:
            rng = np.random.default_rng(self.seed)
            fric = tuple(rng.uniform(0.85, 1.15, 2))
            play_pos = tuple(rng.uniform(-0.5, 0.5, 2) * self._backlash_rad)
        for a, s, pp, f in zip(self._ax, start_deg, play_pos, fric):
            a.q = math.radians(s)
            a.th = (a.q + pp) * GEAR
            a.tc = TC_COULOMB * f
        self._offset = [0, 0, 0]              # encoder zero offsets (counts)
        self._phi = 0.0                       # true platform yaw, rad
        self._update_phi()
        self._phi_read = self._phi            # the yaw the platform encoder sees (platform_lag_s late)
        self._phi_hist: collections.deque = collections.deque()   # (t, yaw) at the solve instants
        self._ticks = 0
        self._loop_count = 0
        self.fault = 0
        self.enabled = False
        self._hello_ok = False
        # protocol-2 session state (the firmware's)
        self._session = P.Session()
        self._session_no = 0
        self._host_seq = 0                    # seq of this host's frames (the legitimate session)
        self.token = 0
        self._homing = False
        self._bounds_set = False
        self._bnd_q8 = [[0, 0], [0, 0]]
        self._bad_token = self._stale_seq = self._hello_busy = 0
        self._raw = P.StreamDecoder(P.H2D_BODY_LEN)
        self._connected = False
        self.button_open = False
        self.link_up = True
        self._rx_quiet_ms = 0
        self._nacks = 0
        self._refused_count = 0
        self._frames_ok = 0
        self._tele_period_ms = max(1, 1000 // int(telemetry_rate_hz))
        self._tele_timer = 0
        self._tele_seq = 0
        self._latest: Telemetry | None = None
        self._history = TelemetryHistory(20000)
        self._refused: list[str] = []
        self._events: list[tuple[float, int, Callable[["SimRig"], None]]] = []
        self._event_seq = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wall0 = 0.0
        self._thread_error: BaseException | None = None

    # ---- time ----------------------------------------------------------------------------
    @property
    def sim_time(self) -> float:
        """Simulated time since construction, s (1 ms resolution)."""
        return self._ticks / CONTROL_RATE_HZ

    def advance(self, dt_s: float) -> None:
        """Non-real-time only: run the simulation for ``dt_s`` seconds."""
        self.advance_to(self.sim_time + dt_s)

    def advance_to(self, t_s: float) -> None:
        if self.realtime:
            d = self._wall0 + t_s - time.monotonic()
            if d > 0:
                time.sleep(d)
            return
        n = int(math.ceil(t_s * CONTROL_RATE_HZ - 1e-6)) - self._ticks
        for _ in range(max(0, n)):
            self._tick()
            self._run_events()

    def step(self, n: int = 1) -> None:
        """Non-real-time only: run ``n`` control ticks (1 ms each)."""
        for _ in range(n):
            self._tick()
            self._run_events()

    def _host_time(self) -> float:
        return self._wall0 + self.sim_time if self.realtime else self.sim_time

    def at(self, t_s: float, fn: Callable[["SimRig"], None]) -> None:
        """Call ``fn(rig)`` once simulated time reaches ``t_s`` (test hook). In real-time mode it
        runs in the simulation thread; use :meth:`interrupt` to deliver a Ctrl-C to the host."""
        with self._lock:
            self._event_seq += 1
            heapq.heappush(self._events, (float(t_s), self._event_seq, fn))

    def after(self, dt_s: float, fn: Callable[["SimRig"], None]) -> None:
        self.at(self.sim_time + dt_s, fn)

    def interrupt(self) -> None:
        """Deliver a KeyboardInterrupt to the host (main thread), as a Ctrl-C would."""
        if self.realtime:
            _thread.interrupt_main()
        else:
            raise KeyboardInterrupt

    def _run_events(self) -> None:
        while self._events and self._events[0][0] <= self.sim_time + 1e-9:
            _, _, fn = heapq.heappop(self._events)
            fn(self)

    def _rt_loop(self) -> None:
        dt = 1.0 / CONTROL_RATE_HZ
        try:
            while not self._stop.is_set():
                due = int((time.monotonic() - self._wall0) / dt)
                n = due - self._ticks
                if n > 200:                                  # fell far behind: drop time
                    self._wall0 += (n - 200) * dt
                    n = 200
                if n > 0:
                    with self._lock:
                        for _ in range(n):
                            self._tick()
                            self._run_events()
                        self._cv.notify_all()
                time.sleep(0.001)
        except BaseException as exc:  # noqa: BLE001 - report to the host on its next call
            self._thread_error = exc

    # ---- the 1 kHz tick: firmware controlTick + plant --------------------------------------
    def _counts(self, i: int) -> int:
        step = 2 * math.pi / CPR[i]
        ang = self._ax[i].q if i < 2 else self._phi_read
        return int(math.floor(ang / step + 0.5)) - self._offset[i]

    def _latch(self, bits: int) -> None:
        self.fault |= bits
        self._disable_motors()

    def _disable_motors(self) -> None:
        for a in self._ax:
            a.duty = 0
        self.enabled = False

    def _tick(self) -> None:
        self._ticks += 1
        self._loop_count = (self._loop_count + 1) & 0xFFFFFFFF
        c = (self._counts(0), self._counts(1))
        if self.button_open:
            self._latch(FAULT_STOP_BUTTON)
        if self._rx_quiet_ms < 60000:
            self._rx_quiet_ms += 1
        if self.enabled and self._rx_quiet_ms > WATCHDOG_MS:
            self._latch(FAULT_WATCHDOG)
        if self.enabled and abs(c[0]) > HARD_LIMIT_COUNTS:
            self._latch(FAULT_LIMIT_PSI)
        if self.enabled and abs(c[1]) > HARD_LIMIT_COUNTS:
            self._latch(FAULT_LIMIT_THETA)
        if self.enabled and self._bounds_set:
            for i in (0, 1):
                q = c[i] * 256
                if q > self._bnd_q8[i][1] + BOUNDS_TOL_COUNTS * 256 or q < self._bnd_q8[i][0] - BOUNDS_TOL_COUNTS * 256:
                    self._latch(FAULT_BOUNDS_PSI if i == 0 else FAULT_BOUNDS_THETA)
        for i, a in enumerate(self._ax):
            v = float(c[i] - a.last_count) * CONTROL_RATE_HZ
            a.vel += VEL_FILTER * (v - a.vel)
            a.last_count = c[i]
            if not self.enabled:
                a.integ = 0.0
                a.stall_ms = 0
                a.stall_ref = c[i]
                a.duty = 0
                continue
            ref = a.target_q8
            if a.ramp_k < a.ramp_len:
                a.ramp_k += 1
                num = (a.target_q8 - a.ramp_start_q8) * a.ramp_k
                ref = a.ramp_start_q8 + (num // a.ramp_len if num >= 0 else -((-num) // a.ramp_len))
            a.cmd_q16, a.vel_q16 = command_step(a.cmd_q16, a.vel_q16, ref, a.ref_prev_q8, *self._bnd_q8[i])
            a.ref_prev_q8 = ref
            vcmd = a.vel_q16 * (CONTROL_RATE_HZ / 65536.0)
            e = a.cmd_q16 / 65536.0 - c[i]
            if (a.vel_q16 == 0 and a.cmd_q16 == ref * 256 and a.ramp_k >= a.ramp_len
                    and -IN_POSITION_COUNTS <= e <= IN_POSITION_COUNTS):
                # as the firmware: at rest within half a count the worm gear holds the load
                # unpowered, so drive nothing (no integrator hunting between two counts)
                a.integ = 0.0
                a.stall_ms = 0
                a.stall_ref = c[i]
                a.duty = 0
                continue
            u_pd = PID_KP * e - PID_KD * a.vel + PID_KFF * vcmd
            u = u_pd + a.integ
            sat_hi, sat_lo = u > DUTY_MAX, u < -DUTY_MAX
            if not ((sat_hi and e > 0) or (sat_lo and e < 0)):
                a.integ += PID_KI * e / CONTROL_RATE_HZ
                a.integ = max(-PID_I_LIMIT, min(PID_I_LIMIT, a.integ))
            u = max(-DUTY_MAX, min(DUTY_MAX, u_pd + a.integ))
            d = int(u + 0.5) if u >= 0 else -int(-u + 0.5)
            if abs(d) >= STALL_DUTY and c[i] == a.stall_ref:
                a.stall_ms += 1
                if a.stall_ms >= STALL_MS:
                    self._latch(FAULT_STALL_PSI if i == 0 else FAULT_STALL_THETA)
                    continue
            else:
                a.stall_ms = 0
                a.stall_ref = c[i]
            a.duty = d
        if not self.enabled:
            for a in self._ax:
                a.duty = 0
        self._plant(1.0 / CONTROL_RATE_HZ)
        self._tele_timer += 1
        if self._tele_timer >= self._tele_period_ms:
            self._tele_timer = 0
            self._update_phi()
            self._delay_phi()
            self._emit_telemetry()

    def _plant(self, dt_tick: float) -> None:
        dt = dt_tick / PLANT_SUBSTEPS
        h = self._backlash_rad / 2
        for a in self._ax:
            d = a.duty
            v = 0.0 if d == 0 else d / 255.0 * (VS - DROP)
            a.v = v
            w, th = a.w, a.th
            for _ in range(PLANT_SUBSTEPS):
                i_m = 0.0 if d == 0 else (v - K_T * w) / R_OHM     # L/R = 0.375 ms: quasi-static
                tau = K_T * i_m
                if a.blocked:
                    w = 0.0
                elif not (w == 0.0 and abs(tau) <= a.tc):
                    sg = (1.0 if w > 0 else -1.0) if w != 0.0 else (1.0 if tau > 0 else -1.0)
                    wn = w + (tau - sg * a.tc - B_VISC * w) / J_MOTOR * dt
                    if w != 0.0 and wn * w < 0:
                        wn = 0.0
                    w = wn
                th += w * dt
            a.w, a.th = w, th
            x = th / GEAR
            if x - a.q > h:
                a.q = x - h
            elif x - a.q < -h:
                a.q = x + h

    def _update_phi(self) -> None:
        try:
            self._pose = solve_chain(self._chain, self._chain_data, math.degrees(self._ax[0].q), math.degrees(self._ax[1].q))
            self._phi = math.radians(self._pose.phi_deg)
        except ChainError:
            pass                                    # the foot cannot follow: the yaw stays put

    def _delay_phi(self) -> None:
        """The platform encoder's yaw: the true yaw ``platform_lag_s`` ago (interpolated)."""
        if self.platform_lag_s <= 0.0:
            self._phi_read = self._phi
            return
        h, t = self._phi_hist, self.sim_time
        h.append((t, self._phi))
        want = t - self.platform_lag_s
        while len(h) > 2 and h[1][0] <= want:
            h.popleft()
        (t0, p0), (t1, p1) = h[0], h[1] if len(h) > 1 else h[0]
        if want <= t0 or t1 <= t0:
            self._phi_read = p0
        else:
            self._phi_read = p0 + (p1 - p0) * min(1.0, (want - t0) / (t1 - t0))

    def _emit_telemetry(self) -> None:
        if not self.link_up or not self._connected:
            return
        c = (self._counts(0), self._counts(1), self._counts(2))
        a0, a1 = self._ax
        tm = Telemetry(
            seq=self._tele_seq, t_s=(self._ticks // 1) / 1000.0,
            psi_deg=c[0] * 360.0 / CPR[0], theta_deg=c[1] * 360.0 / CPR[1], phi_deg=c[2] * 360.0 / CPR[2],
            psi_cmd_deg=(a0.cmd_q16 if self.enabled else c[0] * 65536) / 65536.0 * 360.0 / CPR[0],
            theta_cmd_deg=(a1.cmd_q16 if self.enabled else c[1] * 65536) / 65536.0 * 360.0 / CPR[1],
            duty=(a0.duty / 255.0, a1.duty / 255.0), fault=self.fault, enabled=self.enabled,
            loop_count=self._loop_count, counts=c, host_time_s=self._host_time(),
            fault_names=fault_names(self.fault))
        self._tele_seq = (self._tele_seq + 1) & 0xFF
        self._latest = tm
        self._history.append(tm)

    # ---- host side: link --------------------------------------------------------------------
    def _check_thread(self) -> None:
        if self._thread_error is not None:
            exc, self._thread_error = self._thread_error, None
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
        verdict = self._session.check(P.Message(0, self._host_seq, b"", self.token))
        if verdict != "ok":
            self._count_session(verdict)
            raise RigError(f"no reply from the sim rig to {what}: the firmware refused the frame ({verdict}; "
                           f"another sender started a new session on the port)")
        self._rx_quiet_ms = 0
        self._frames_ok += 1

    def _count_session(self, verdict: str) -> None:
        if verdict == "bad_token":
            self._bad_token += 1
        elif verdict == "stale_seq":
            self._stale_seq += 1

    def _nack(self, what: str, reason: str) -> RigRefused:
        self._nacks += 1
        extra = f" (faults: {', '.join(fault_names(self.fault))})" if self.fault else ""
        return RigRefused(f"rig refused {what}: {reason} -- {NACK_TEXT[reason]}{extra}",
                          code=NACK[reason], reason=reason)

    def _hello(self, version: int) -> bool | None:
        """handleHello(): None if ignored (motors enabled), else whether the version matched."""
        if self.enabled:
            self._hello_busy += 1
            return None
        self._hello_ok = version == PROTOCOL_VERSION
        self._homing = False
        self._bounds_set = False
        self._bnd_q8 = [[0, 0], [0, 0]]
        if self._hello_ok:
            self._session_no += 1
            self._session.start(secrets.randbits(32) or 1, 0)
        else:
            self._session.end()
        self._rx_quiet_ms = 0
        return self._hello_ok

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
            if self._hello(self.protocol_version) is None:
                self._connected = False
                raise RigError("no HELLO_REPLY from the sim rig: its motors are enabled by another session")
            self.token = self._session.token
            self._host_seq = 0
            self._frames_ok += 1
            deg = [360.0 / c for c in CPR]
            self.info = FirmwareInfo(
                protocol_version=PROTOCOL_VERSION, firmware_version=FIRMWARE_VERSION, counts_per_rev=CPR,
                control_rate_hz=CONTROL_RATE_HZ, setpoint_rate_hz=SETPOINT_RATE_HZ,
                limit_deg=((LIMIT_MIN_COUNTS * deg[0], LIMIT_MAX_COUNTS * deg[0]),
                           (LIMIT_MIN_COUNTS * deg[1], LIMIT_MAX_COUNTS * deg[1])),
                max_velocity_dps=(VMAX_COUNTS_S * deg[0], VMAX_COUNTS_S * deg[1]),
                max_acceleration_dps2=(AMAX_COUNTS_S2 * deg[0], AMAX_COUNTS_S2 * deg[1]),
                backend="sim" + ("" if self.realtime else ":fast"))
            self._emit_telemetry()
        if self.realtime and self._thread is None:
            self._stop.clear()
            self._wall0 = time.monotonic() - self.sim_time
            self._thread = threading.Thread(target=self._rt_loop, name="sim-rig", daemon=True)
            self._thread.start()
        return self.info

    def close(self) -> None:
        with self._lock:
            if self._connected and self.link_up and self._session.token == self.token:
                self._disable_motors()
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self._thread = None
        with self._lock:
            self._connected = False
            self.info = None

    # ---- the firmware's command handlers (handleFrame): None = ACK, else the NACK reason ------
    def _handle(self, type_: int, body: bytes = b"") -> str | None:
        if type_ == P.ENABLE:
            return self._do_enable()
        if type_ == P.DISABLE:
            self._disable_motors()
            return None
        if type_ == P.HOME_BEGIN:
            if self.enabled:
                return "busy"
            self._homing = True
            return None
        if type_ == P.HOME_END:
            self._homing = False
            return None
        if type_ == P.ZERO:
            if self.enabled:
                return "busy"
            if not self._homing:
                return "not_homing"
            if self._bounds_set:
                return "bounds_set"
            for i in range(3):
                self._offset[i] += self._counts(i)
            for a in self._ax:
                a.last_count = a.stall_ref = 0
            return None
        if type_ == P.SETPOINT:
            cd0, cd1, dur = P.struct.unpack("<iiH", body)
            reason = self._setpoint(cd0, cd1, dur)
            if reason is not None:
                self._refused_count += 1
            return reason
        if type_ == P.SET_BOUNDS:
            return self._do_set_bounds(P.struct.unpack("<iiii", body))
        if type_ == P.ESTOP:
            self._latch(FAULT_ESTOP)
            return None
        if type_ == P.CLEAR_FAULT:
            if not self._homing:
                return "not_homing"
            if self.button_open:
                self.fault |= FAULT_STOP_BUTTON
                return "button_open"
            self.fault = 0
            return None
        if type_ == P.SET_TELEMETRY_RATE:
            hz = P.struct.unpack("<H", body)[0]
            if not 10 <= hz <= 200:
                return "bad_value"
            self._tele_period_ms = 1000 // hz
            return None
        if type_ in (P.HEARTBEAT, P.GET_STATUS):
            return None
        return "unknown_type"

    def _do_enable(self) -> str | None:
        if not self._hello_ok:
            return "no_hello"
        if self._homing:
            return "homing"
        if not self._bounds_set:
            return "no_bounds"
        if self.button_open:
            self._latch(FAULT_STOP_BUTTON)
            return "button_open"
        if self.fault:
            return "fault_latched"
        if not self.enabled:
            c = (self._counts(0), self._counts(1))
            for i in (0, 1):
                if not self._bnd_q8[i][0] <= c[i] * 256 <= self._bnd_q8[i][1]:
                    return "limit"
            for i, a in enumerate(self._ax):
                a.cmd_q16 = c[i] * 65536
                a.vel_q16 = 0
                a.target_q8 = a.ramp_start_q8 = a.ref_prev_q8 = c[i] * 256
                a.ramp_len = a.ramp_k = 0
                a.integ = 0.0
                a.stall_ms = 0
                a.stall_ref = c[i]
            self.enabled = True
        return None

    def _do_set_bounds(self, cd: tuple[int, int, int, int]) -> str | None:
        if self.enabled:
            return "busy"
        if self._bounds_set:
            return "bounds_set"
        if any(abs(x) > 18000 for x in cd):
            return "limit"
        q = [P.cdeg_to_q8(x, CPR[0] if i < 2 else CPR[1]) for i, x in enumerate(cd)]
        if cd[0] > cd[1] or cd[2] > cd[3]:
            return "bad_value"
        if any(not LIMIT_MIN_COUNTS * 256 <= x <= LIMIT_MAX_COUNTS * 256 for x in q):
            return "limit"
        self._bnd_q8 = [[q[0], q[1]], [q[2], q[3]]]
        self._bounds_set = True
        return None

    def _command(self, type_: int, body: bytes = b"", what: str = "") -> None:
        """A request of this host's session: frame in, handler, NACK -> RigRefused."""
        what = what or P.TYPE_NAMES.get(type_, hex(type_))
        with self._lock:
            self._rx(what)
            reason = self._handle(type_, body)
            if reason is not None:
                raise self._nack(what, reason)

    def send_raw(self, data: bytes) -> None:
        """Wire bytes from another sender on the port (tests): decoded like the firmware's parser
        and put through the same session checks -- a frame without this session's token or with
        a stale seq is ignored and counted (an ESTOP is carried out anyway), a HELLO while the
        motors are enabled is ignored; what passes is carried out (its reply goes nowhere)."""
        with self._lock:
            if not self.link_up:
                return
            for res in self._raw.feed(bytes(data)):
                if isinstance(res, P.Rejected):
                    if res.reason == "unknown_type" and res.header is not None:
                        v = self._session.check(res.header)
                        self._count_session(v)
                        if v == "ok":
                            self._nacks += 1
                    continue
                if res.type == P.HELLO:
                    self._hello(res.body[0])
                    continue
                if res.type == P.ESTOP:
                    self._latch(FAULT_ESTOP)
                v = self._session.check(res)
                if v != "ok":
                    self._count_session(v)
                    continue
                self._rx_quiet_ms = 0
                self._frames_ok += 1
                if self._handle(res.type, res.body) is not None:
                    self._nacks += 1

    # ---- commands ----------------------------------------------------------------------------
    def enable(self) -> None:
        with self._lock:
            self._refused.clear()
        self._command(P.ENABLE)

    def disable(self) -> None:
        self._command(P.DISABLE)

    def zero(self) -> None:
        self._command(P.ZERO)

    def home_begin(self) -> None:
        self._command(P.HOME_BEGIN)

    def home_end(self) -> None:
        self._command(P.HOME_END)

    def set_bounds(self, psi_deg: tuple[float, float], theta_deg: tuple[float, float]) -> None:
        p, t = bounds_cdeg(psi_deg), bounds_cdeg(theta_deg)
        self._command(P.SET_BOUNDS, P.bounds_body(p, t),
                      what=f"SET_BOUNDS psi [{p[0] / 100:g}, {p[1] / 100:g}] theta [{t[0] / 100:g}, {t[1] / 100:g}] deg")

    def send_setpoint(self, psi_deg: float, theta_deg: float, duration_s: float | None = None,
                      wait: bool = False) -> None:
        with self._lock:
            if self._refused:
                code = self._refused.pop(0)
                self._refused.clear()
                raise RigRefused(f"rig refused a setpoint: {code} -- {NACK_TEXT[code]}", reason=code)
            dur = 0 if duration_s is None else int(round(duration_s * 1000.0))
            if not 0 <= dur <= 60000:
                raise RigError(f"setpoint duration {duration_s} s outside 0..60 s")
            self._check_thread()
            if not self._connected:
                raise RigError("sim rig is not connected (call connect() first)")
            if not self.link_up:
                return                                # lost on the wire
            self._rx(f"SETPOINT ({psi_deg:.2f}, {theta_deg:.2f}) deg")
            reason = self._handle(P.SETPOINT, P.setpoint_body(int(round(psi_deg * 100.0)),
                                                              int(round(theta_deg * 100.0)), dur))
            if reason is not None:
                self._nacks += 1
                what = f"SETPOINT ({psi_deg:.2f}, {theta_deg:.2f}) deg"
                if wait:
                    extra = f" (faults: {', '.join(fault_names(self.fault))})" if self.fault else ""
                    raise RigRefused(f"rig refused {what}: {reason} -- {NACK_TEXT[reason]}{extra}",
                                     code=NACK[reason], reason=reason)
                self._refused.append(reason)

    def _setpoint(self, cd0: int, cd1: int, dur: int) -> str | None:
        """handleSetpoint(): None if accepted, else the NACK reason."""
        if self.fault:
            return "fault_latched"
        if not self.enabled:
            return "not_enabled"
        if dur == 0:
            dur = 1000 // SETPOINT_RATE_HZ
        tq = []
        for i, cd in enumerate((cd0, cd1)):
            if abs(cd) > 18000:
                return "limit"
            q = P.cdeg_to_q8(cd, CPR[i])
            if not LIMIT_MIN_COUNTS * 256 <= q <= LIMIT_MAX_COUNTS * 256:
                return "limit"
            if not self._bnd_q8[i][0] <= q <= self._bnd_q8[i][1]:
                return "limit"
            stepq = abs(q - self._ax[i].target_q8)
            if stepq * 1000 > VMAX_COUNTS_S * 256 * dur + 1000:
                return "velocity"
            tq.append(q)
        for a, q in zip(self._ax, tq):
            a.ramp_start_q8 = a.ref_prev_q8
            a.target_q8 = q
            a.ramp_len = dur
            a.ramp_k = 0
        return None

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
            self._latch(FAULT_ESTOP)                  # carried out whatever the session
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
            return RigStatus(frames_ok=self._frames_ok, nacks=self._nacks,
                             setpoints_refused=self._refused_count, fault=self.fault,
                             bad_token=self._bad_token, stale_seq=self._stale_seq,
                             hello_busy=self._hello_busy)

    def move_to(self, psi_deg: float, theta_deg: float, speed_dps: float = 20.0,
                settle_tol_deg: float = 0.5, timeout_s: float = 10.0) -> Telemetry:
        if self.realtime:
            return super().move_to(psi_deg, theta_deg, speed_dps, settle_tol_deg, timeout_s)
        dt = 1.0 / SETPOINT_RATE_HZ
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
            self.button_open = bool(open_)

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
            self._offset[i] -= int(round(deg / 360.0 * CPR[i]))

    def link(self, up: bool) -> None:
        """Cut (``False``) or restore the link in both directions."""
        with self._lock:
            self.link_up = bool(up)

    def truth(self) -> dict[str, float]:
        """Ground truth: t (simulated s), psi, theta, phi, alpha, beta (deg), w_psi, w_theta (gimbal
        deg/s), v_psi, v_theta (V), duty_psi, duty_theta, button, link, and motor_psi, motor_theta
        (each motor's angle over the gear ratio, deg: the gimbal lags it inside the backlash)."""
        with self._lock:
            self._update_phi()
            a0, a1 = self._ax
            pose = self._pose
            return {"t": self.sim_time, "psi": math.degrees(a0.q), "theta": math.degrees(a1.q),
                    "phi": math.degrees(self._phi),
                    "alpha": pose.alpha_deg if pose else 0.0, "beta": pose.beta_deg if pose else 0.0,
                    "w_psi": math.degrees(a0.w / GEAR), "w_theta": math.degrees(a1.w / GEAR),
                    "v_psi": a0.v, "v_theta": a1.v, "duty_psi": a0.duty / 255.0, "duty_theta": a1.duty / 255.0,
                    "button": float(self.button_open), "link": float(self.link_up),
                    "motor_psi": math.degrees(a0.th / GEAR), "motor_theta": math.degrees(a1.th / GEAR)}
