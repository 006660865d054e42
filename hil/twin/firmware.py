"""The rig firmware (hil/firmware/ankle_rig/ankle_rig.ino, config.h) re-implemented in Python
with its integer semantics, for the twin.

* streamed setpoints are ramped linearly over their duration (default 10 ms) and the command
  follows that reference limited to 45 °/s and 180 °/s² (:func:`command_step`, the firmware's
  integer arithmetic bit for bit), braking so as to stay inside the session bounds; PID + velocity
  feed-forward with conditional-integration anti-windup, output limit ±245/255 (:func:`pid_step`,
  the firmware's fixed point bit for bit);
* the protocol-2 session rules: a session per HELLO (token, strictly increasing seq), ENABLE only
  after SET_BOUNDS (once per session, within ±40°) and with the gimbals inside them, ZERO /
  CLEAR_FAULT only in the homing state, ZERO not after the bounds; frames of another sender go
  through the same checks (:meth:`Firmware.receive_wire`);
* refusals (NACK reasons) of setpoints outside ±40° or the session bounds or faster than 45 °/s,
  while not enabled or while a fault is latched;
* latched faults: communication watchdog (no frame for 200 ms while enabled), ESTOP, patient stop
  button, stall (|duty| ≥ 200/255 for 400 ms without an encoder count), hard limit ±45°, measured
  position outside the session bounds by more than 1°;
* motor-current sensing (:func:`current_step`, the firmware's integer arithmetic bit for bit): the
  offset calibrated at ENABLE, the session's current limit (SET_BOUNDS) capping the drive, the
  brake capping it before the limit where a moving gimbal's current rises fast towards it, the
  back-off when it held for 40 ms and then ``overload``, and the ``sense`` faults.

The constants are config.h's; tests/hil/test_twin_constants.py parses the C sources and fails when
one of them differs from the value here. The encoders are read through ``read_counts`` (the
plant's absolute counts); ZERO keeps an offset, as the firmware resets its counters. The current
sense is read through ``read_sense`` (the ADC samples of the last tick per motor: sum, count).
"""
from __future__ import annotations

import secrets
from typing import Callable

from ankle_ocp.faults import (FAULT_BOUNDS_PSI, FAULT_BOUNDS_THETA, FAULT_ESTOP, FAULT_LIMIT_PSI, FAULT_LIMIT_THETA,
                              FAULT_OVERLOAD_PSI, FAULT_OVERLOAD_THETA, FAULT_SENSE_PSI, FAULT_SENSE_THETA,
                              FAULT_STALL_PSI, FAULT_STALL_THETA, FAULT_STOP_BUTTON, FAULT_WATCHDOG, fault_names)
from hil import protocol as P
from hil.base import Telemetry
from hil.protocol import NACK_CODES

PROTOCOL_VERSION = P.PROTOCOL_VERSION
FIRMWARE_VERSION = "0.8.1-sim"

# ---- config.h -------------------------------------------------------------------------------
CPR = (1440, 1440, 4096)                 #: CPR_PSI, CPR_THETA, CPR_PHI
CONTROL_RATE_HZ = 1000
SETPOINT_RATE_HZ = 100
TELEMETRY_RATE_HZ = 100
LIMIT_MIN_COUNTS, LIMIT_MAX_COUNTS = -160, 160
HARD_LIMIT_COUNTS = 180
VMAX_COUNTS_S = 180
AMAX_COUNTS_S2 = 720
CATCHUP_GAIN_PCT = 100         # the command no faster than the stream's own speed ...
CATCHUP_FLOOR_COUNTS_S = 4     # ... plus 1 deg/s (catchup_cap)
BOUNDS_TOL_COUNTS = 4
WATCHDOG_MS = 200
STALL_DUTY, STALL_MS = 200, 400
IN_POSITION_COUNTS = 0.5                 #: command at rest and |error| <= this -> motor off
PID_KP, PID_KI, PID_KD, PID_KFF = 30.0, 300.0, 0.15, 1.15
PID_I_LIMIT = 120.0
DUTY_MAX = 245
VEL_FILTER = 0.2
TELEMETRY_MIN_HZ, TELEMETRY_MAX_HZ = 10, 200
SETPOINT_MAX_MS = 60000
MAX_ABS_CDEG = 18000
# current sensing (config.h)
SENSE_MA_PER_LSB = 5
CURRENT_CEILING_MA = 1500
CURRENT_DUTY_MIN = 32
CURRENT_FILTER_SHIFT = 2
CAP_DOWN, CAP_UP = 3, 1
BRAKE_FROM_16THS, BRAKE_SLOW_SHIFT, BRAKE_LEAD, BRAKE_DOWN, BRAKE_UP = 7, 4, 4, 16, 4
BRAKE_STILL_MS, BRAKE_MOVING_MS, BRAKE_ACCEL_Q16, BRAKE_LAG_COUNTS, BRAKE_FREE_COUNTS = 60, 50, 600, 2, 2
HALT_MS = 20
HELD_FROM_8THS = 6
HELD_MIN_MA = 600
HELD_STILL_MS = 60
OVERLOAD_MS = 40
BACKOFF_COUNTS_S = 20
BACKOFF_MIN_COUNTS = 12
BACKOFF_MAX_MS = 3000
SENSE_SETTLE_MS, SENSE_CAL_MS = 10, 32
SENSE_OFFSET_MAX_LSB = 10
SENSE_CHECK_DUTY, SENSE_MIN_MA, SENSE_LOW_MS = 60, 60, 200
SENSE_SAT_LSB, SENSE_SAT_MS = 1020, 5
SENSE_IDLE_MAX_MA = 50
BACKOFF_Q8 = BACKOFF_COUNTS_S * 256 // CONTROL_RATE_HZ     #: per tick, as the firmware computes it
#: hp_current_step's result bits
I_OVER, I_TRIP, I_SENSE = 1, 2, 4
_RECIP = (0, 0, 32768, 21845, 16384, 13107, 10923, 9362, 8192)          #: 65536 // n
_I_SCALE = SENSE_MA_PER_LSB * 255 * 32 // 16    #: motor mA = i * this / max(d, _D_MIN)
_D_MIN = CURRENT_DUTY_MIN * 32
_I_IDLE_MAX = SENSE_IDLE_MAX_MA * 16 // SENSE_MA_PER_LSB
# the servo's fixed-point coefficients, as hilproto.c derives them from the gains
KP_Q4 = int(PID_KP * 16.0 + 0.5)
KI_Q8 = int(PID_KI / CONTROL_RATE_HZ * 256.0 + 0.5)
KD_Q10 = int(PID_KD * 16.0 * 1024.0 + 0.5)
KFF_Q7 = int(PID_KFF * CONTROL_RATE_HZ * 256.0 / 65536.0 * 128.0 + 0.5)
VF_Q10 = int(VEL_FILTER * 1024.0 + 0.5)
I_MAX_Q16 = int(PID_I_LIMIT * 65536.0)
E_MAX_Q16 = 64 * 65536
IN_POSITION_Q16 = int(IN_POSITION_COUNTS * 65536.0)
# the command limiter's constants, as the firmware computes them (counts x 65536 per tick)
VMAX_Q16 = (VMAX_COUNTS_S << 16) // CONTROL_RATE_HZ
AMAX_Q16 = (AMAX_COUNTS_S2 << 16) // (CONTROL_RATE_HZ * CONTROL_RATE_HZ)

#: NACK reason -> code (hil/protocol.py mirrors PROTOCOL.md)
NACK = {reason: code for code, reason in NACK_CODES.items()}


def stop_distance(v: int) -> int:
    """stopDist(): distance (counts x 65536) the command covers moving at ``v`` this tick and then
    braking by AMAX per tick, v + (v - A) + (v - 2A) + ... (positive terms); 0 for v <= 0."""
    if v <= 0:
        return 0
    if v > 65535:                     # as the firmware (16-bit arithmetic there): never fits
        return 0xFFFFFFFF
    q = v // AMAX_Q16
    return (q + 1) * v - AMAX_Q16 * (q * (q + 1) // 2)


def catchup_cap(step_q8: int, dur: int) -> int:
    """hp_catchup_cap(): the command's speed cap (counts x 65536 per tick) for a setpoint's step
    from the previous target over ``dur`` ms: CATCHUP_GAIN_PCT % of the stream's own speed plus
    CATCHUP_FLOOR_COUNTS_S, so that a late or bunched stream is caught up at about its own speed."""
    return (abs(step_q8) * 256 // dur) * CATCHUP_GAIN_PCT // 100 + CATCHUP_FLOOR_COUNTS_S * 65536 // CONTROL_RATE_HZ


def command_step(cmd_q16: int, vel_q16: int, ref_q8: int, ref_prev_q8: int, lo_q8: int, hi_q8: int,
                 vcap_q16: int | None = None) -> tuple[int, int]:
    """One 1 kHz step of the firmware's command limiter (controlTick), bit for bit: returns
    (cmd_q16, vel_q16). The velocity changes by -A, 0 or +A per tick (or lands on the reference),
    |v| <= VMAX and ``vcap_q16`` (:func:`catchup_cap`; VMAX if None) unless braking from above it,
    and the command never passes the bounds (see hil/PROTOCOL.md)."""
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
    if vcap_q16 is not None:                      # the stream's cap, unless braking by A from above it
        cap = max(abs(v0) - A, vcap_q16)
        vd = max(-cap, min(cap, vd))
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


class CurrentState:
    """hp_current_t: one motor's current sensing and limiter (see :func:`current_step`); 16-bit
    fixed point as the firmware: currents in LSB × 16, duties × 32."""

    __slots__ = ("i", "d_rc", "d", "raw", "cal", "off", "cap", "lim", "brk", "es", "still_ms", "move_ms", "vs",
                 "calm_ms", "free_n", "over_ms", "low_ms", "sat_ms", "idle_ms", "rest_ms")

    def __init__(self):
        self.i = self.d_rc = self.d = self.raw = self.cal = self.off = self.es = self.still_ms = self.move_ms = 0
        self.vs = self.calm_ms = self.free_n = 0
        self.cap = self.lim = self.brk = DUTY_MAX
        self.over_ms = self.low_ms = self.sat_ms = self.idle_ms = self.rest_ms = 0


def current_step(s: CurrentState, raw_sum: int, n: int, duty_prev: int, demand: int, still: bool, enabled: bool,
                 limit_ma: int, vcmd: int = 0, lag: int = 0) -> int:
    """hp_current_step, bit for bit: one tick of a motor's current sensing. The mean of the last
    tick's ADC samples, the filtered bridge current and |duty| (the same filter after the RC's
    lag: the motor current is their ratio), the calibration at rest, the limiter's duty cap
    (over the limit it falls, and faster where the brake predicts the limit: a moving gimbal above
    BRAKE_FROM_16THS/16 of it, rising fast, within BRAKE_LAG_COUNTS of its command (``lag``) or not BRAKE_FREE_COUNTS
    counts on since; then rises back), and the events: I_OVER, I_TRIP (the drive
    held back for OVERLOAD_MS: over the limit, or halted and capped, or still and drawing above
    HELD_FROM_8THS/8 of it and HELD_MIN_MA), I_SENSE (saturated, nothing while driving, a current while off)."""
    ev = 0
    ad = -duty_prev if duty_prev < 0 else duty_prev
    am = -demand if demand < 0 else demand
    n = min(n, 8)
    raw = s.raw
    if n:
        raw = raw_sum << 4 if n == 1 else (raw_sum * _RECIP[n]) >> 12
        if raw_sum >= n * SENSE_SAT_LSB:
            s.sat_ms = min(s.sat_ms + 1, 60000)
        else:
            s.sat_ms = 0
        s.raw = raw
    if s.sat_ms >= SENSE_SAT_MS:
        ev |= I_SENSE
    if duty_prev == 0 and still:
        s.rest_ms = min(s.rest_ms + 1, 60000)
    else:
        s.rest_ms = 0
    s.still_ms = min(s.still_ms + 1, 60000) if still else 0     # moving: a count at most BRAKE_STILL_MS apart
    s.move_ms = 0 if s.still_ms > BRAKE_STILL_MS else min(s.move_ms + 1, 60000)
    vcmd = -vcmd if vcmd < 0 else vcmd                  # the command accelerating: its current rises too
    s.vs += (vcmd - s.vs) >> BRAKE_SLOW_SHIFT
    s.calm_ms = 0 if vcmd - s.vs > BRAKE_ACCEL_Q16 else min(s.calm_ms + 1, 60000)
    if lag <= BRAKE_LAG_COUNTS:                         # behind its command and counting on: catching up
        s.free_n = 0
    elif not still:
        s.free_n = min(s.free_n + 1, 255)
    if s.rest_ms == SENSE_SETTLE_MS:
        s.cal = raw
    elif s.rest_ms > SENSE_SETTLE_MS:
        s.cal += (raw - s.cal) >> 3
    x = raw - s.off if raw > s.off else 0
    i = s.i + ((x - s.i) >> CURRENT_FILTER_SHIFT)
    d_rc = s.d_rc + ((((ad << 5) - s.d_rc) * 3) >> 3)
    df = s.d + ((d_rc - s.d) >> CURRENT_FILTER_SHIFT)
    s.i, s.d_rc, s.d = i, d_rc, df
    if not enabled:
        s.cap = s.lim = s.brk = DUTY_MAX
        s.es = s.free_n = 0
        s.over_ms = s.low_ms = s.idle_ms = 0
        return ev
    d = df if df > _D_MIN else _D_MIN
    i_scaled = i * _I_SCALE
    ld = limit_ma * d
    e = i_scaled - ld                           # the margin to the limit, and the brake's prediction of it
    s.es += (e - s.es) >> BRAKE_SLOW_SHIFT
    over = e > 0
    brake = (not over and s.move_ms >= BRAKE_MOVING_MS and s.calm_ms >= BRAKE_MOVING_MS
             and (lag <= BRAKE_LAG_COUNTS or s.free_n < BRAKE_FREE_COUNTS)
             and s.es * 16 > -ld * (16 - BRAKE_FROM_16THS)
             and e + BRAKE_LEAD * (e - s.es) > 0)
    lim, brk = s.lim, s.brk
    if over:
        lim = max(0, min(lim, ad) - CAP_DOWN)
        ev |= I_OVER
    elif lim < DUTY_MAX:
        lim = min(DUTY_MAX, lim + CAP_UP)
    if brake:                                   # the brake's own cap, back soon after a false alarm
        brk = max(0, min(brk, ad) - BRAKE_DOWN)
    elif brk < DUTY_MAX:
        brk = min(DUTY_MAX, brk + BRAKE_UP)
    s.lim, s.brk = lim, brk
    s.cap = cap = min(lim, brk)
    # held back: over, or halted demanding more than the cap, or without a count for HELD_STILL_MS drawing
    # above HELD_FROM_8THS/8 of the limit and HELD_MIN_MA (a free gimbal drawing that much makes a count sooner)
    if over or (s.still_ms >= HALT_MS and cap < DUTY_MAX and am > cap) \
            or (s.still_ms >= HELD_STILL_MS and 8 * i_scaled > HELD_FROM_8THS * ld and i_scaled > HELD_MIN_MA * d):
        s.over_ms = min(s.over_ms + 1, 60000)
        if s.over_ms >= OVERLOAD_MS:
            ev |= I_TRIP
    else:
        s.over_ms = 0
    if ad >= SENSE_CHECK_DUTY:                  # the ms driven reading nothing, less those reading a current
        if i_scaled < SENSE_MIN_MA * d:
            s.low_ms = min(s.low_ms + 1, 60000)
        elif s.low_ms:
            s.low_ms -= 1
    if s.low_ms >= SENSE_LOW_MS:
        ev |= I_SENSE
    if duty_prev == 0:
        s.idle_ms = min(s.idle_ms + 1, 60000)
    else:
        s.idle_ms = 0
    if s.idle_ms >= SENSE_CAL_MS and i > _I_IDLE_MAX:
        ev |= I_SENSE
    return ev


def current_calibrate(s: CurrentState) -> str | None:
    """hp_current_calibrate (ENABLE): None, or the NACK reason ``sense``."""
    if s.rest_ms < SENSE_CAL_MS or s.cal > SENSE_OFFSET_MAX_LSB * 16:
        return "sense"
    s.off = s.cal
    s.i = s.d_rc = s.d = s.es = 0
    s.cap = s.lim = s.brk = DUTY_MAX
    s.over_ms = s.low_ms = s.idle_ms = 0
    return None


def current_ma(s: CurrentState) -> int:
    """hp_current_ma: the motor-current estimate (telemetry), mA (truncated as C's division)."""
    return min(65535, s.i * _I_SCALE // (s.d if s.d > _D_MIN else _D_MIN))


def pid_velocity(vel16: int, dc: int) -> int:
    """hp_pid_velocity: the filtered measured velocity (counts/s × 16) after a count change dc."""
    dc = max(-8, min(8, dc))
    return vel16 + (((dc * 16 * CONTROL_RATE_HZ) - vel16) * VF_Q10 >> 10)


def pid_step(vel16: int, integ: int, e_q16: int, vcmd_q16: int, cap: int) -> tuple[int, int]:
    """hp_pid_step, bit for bit: (demand in duty, the new integral ×65536) for the error e_q16
    (counts ×65536) and the command velocity (counts ×65536 per tick); anti-windup at ±cap."""
    e = max(-E_MAX_Q16, min(E_MAX_Q16, e_q16))
    u_pd = ((e * KP_Q4) >> 12) - ((vel16 * KD_Q10) >> 10) + ((vcmd_q16 * KFF_Q7) >> 7)
    u = u_pd + (integ >> 8)
    lim = cap << 8
    if not ((u > lim and e > 0) or (u < -lim and e < 0)):
        integ = max(-I_MAX_Q16, min(I_MAX_Q16, integ + ((e * KI_Q8) >> 8)))
    u = max(-DUTY_MAX * 256, min(DUTY_MAX * 256, u_pd + (integ >> 8)))
    return ((u + 128) >> 8 if u >= 0 else -((-u + 128) >> 8)), integ


class AxisState:
    """The firmware's state of one gimbal axis (axis_t), and the duty it drives the motor with."""

    __slots__ = ("cmd_q16", "vel_q16", "ref_prev_q8", "ramp_start_q8", "target_q8", "ramp_len", "ramp_k", "integ",
                 "vel16", "last_count", "stall_ref", "stall_ms", "duty", "cur", "demand", "vcap_q16")

    def __init__(self):
        self.cmd_q16 = self.vel_q16 = self.ref_prev_q8 = self.ramp_start_q8 = self.target_q8 = 0
        self.ramp_len = self.ramp_k = 0
        self.vcap_q16 = catchup_cap(0, 1)      # the command's speed cap from the stream's own speed
        self.integ = self.vel16 = 0            # hp_pid_t: integral (duty x 65536), velocity (counts/s x 16)
        self.last_count = self.stall_ref = self.stall_ms = 0
        self.duty = 0
        self.cur = CurrentState()
        self.demand = 0

    def hold(self, count: int) -> None:
        """Motor off at ``count``: no integral, no stall timing."""
        self.integ = 0
        self.stall_ms = 0
        self.stall_ref = count
        self.duty = 0
        self.demand = 0


class Firmware:
    """The firmware's state and handlers. ``read_counts(i)`` gives encoder ``i``'s absolute count
    (ψ, θ, φ); the firmware reports it relative to the last ZERO. Handlers return None for an ACK
    or the NACK reason; counters are the STATUS reply's."""

    def __init__(self, read_counts: Callable[[int], int],
                 read_sense: Callable[[int], tuple[int, int]] | None = None):
        self._read = read_counts
        self._sense = read_sense or (lambda i: (0, 4))
        self.ilim_ma = [0, 0]                 # this session's current limits (SET_BOUNDS)
        self.bo_axis = -1                     # backing off this gimbal after an overload (-1: no)
        self.bo_dir = 0
        self.bo_ref_q8 = [0, 0]
        self.bo_c0 = 0
        self.bo_ms = 0
        self.overloads = 0                    # back-offs started since power-up (the tests count them)
        self.peak_ma = [0, 0]                 # the highest motor-current estimate of each motor while enabled
        self.over_ms = 0                      # ms either motor was over its limit (the limiter engaged)
        self.axes = (AxisState(), AxisState())
        self.offset = [read_counts(i) for i in range(3)]   # counts start at 0 at power-up, as the firmware's
        self.zeroed = False                   # a ZERO since power-up (TELEMETRY flag)
        self.millis = 0
        self.loop_count = 0
        self.fault = 0
        self.enabled = False
        self.hello_ok = False
        self.session = P.Session()
        self.session_no = 0
        self.homing = False
        self.bounds_set = False
        self.bnd_q8 = [[0, 0], [0, 0]]
        self.bad_token = self.stale_seq = self.hello_busy = 0
        self.wire = P.StreamDecoder(P.H2D_BODY_LEN)
        self.button_open = False              # the stop button input (open = pressed or cut)
        self.rx_quiet_ms = 0
        self.nacks = 0
        self.refused_count = 0
        self.frames_ok = 0
        self.tele_period_ms = max(1, 1000 // TELEMETRY_RATE_HZ)
        self.tele_timer = 0
        self.tele_seq = 0

    def count(self, i: int) -> int:
        return self._read(i) - self.offset[i]

    # ---- faults and motors -----------------------------------------------------------------
    def latch(self, bits: int) -> None:
        self.fault |= bits
        self.disable_motors()

    def disable_motors(self) -> None:
        for a in self.axes:
            a.duty = 0
            a.demand = 0
        self.enabled = False
        self.bo_axis = -1

    # ---- frames in ----------------------------------------------------------------------------
    def accept(self, msg: P.Message) -> str:
        """The session check of one frame (hp_session_check): 'ok' feeds the watchdog and counts
        the frame; a refused frame is counted as bad_token / stale_seq."""
        verdict = self.session.check(msg)
        if verdict != "ok":
            self.count_refused(verdict)
        else:
            self.rx_quiet_ms = 0
            self.frames_ok += 1
        return verdict

    def count_refused(self, verdict: str) -> None:
        if verdict == "bad_token":
            self.bad_token += 1
        elif verdict == "stale_seq":
            self.stale_seq += 1

    def receive_wire(self, data: bytes) -> None:
        """Wire bytes from the port (serviceRx + handleFrame; replies go nowhere): a frame without
        this session's token or with a stale seq is ignored and counted (an ESTOP is carried out
        anyway), a HELLO while the motors are enabled is ignored; what passes is carried out."""
        for res in self.wire.feed(bytes(data)):
            if isinstance(res, P.Rejected):
                if res.reason == "unknown_type" and res.header is not None:
                    verdict = self.session.check(res.header)
                    self.count_refused(verdict)
                    if verdict == "ok":
                        self.nacks += 1
                continue
            if res.type == P.HELLO:
                self.hello(res.body[0])
                continue
            if res.type == P.ESTOP:
                self.latch(FAULT_ESTOP)
            if self.accept(res) != "ok":
                continue
            if self.handle(res.type, res.body) is not None:
                self.nacks += 1

    def hello(self, version: int) -> bool | None:
        """handleHello(): None if ignored (motors enabled), else whether the version matched."""
        if self.enabled:
            self.hello_busy += 1
            return None
        self.hello_ok = version == PROTOCOL_VERSION
        self.homing = False
        self.bounds_set = False
        self.bnd_q8 = [[0, 0], [0, 0]]
        self.ilim_ma = [0, 0]
        if self.hello_ok:
            self.session_no += 1
            self.session.start(secrets.randbits(32) or 1, 0)
        else:
            self.session.end()
        self.rx_quiet_ms = 0
        return self.hello_ok

    # ---- the command handlers (handleFrame): None = ACK, else the NACK reason -----------------
    def handle(self, type_: int, body: bytes = b"") -> str | None:
        if type_ == P.ENABLE:
            return self._enable()
        if type_ == P.DISABLE:
            self.disable_motors()
            return None
        if type_ == P.HOME_BEGIN:
            if self.enabled:
                return "busy"
            self.homing = True
            return None
        if type_ == P.HOME_END:
            self.homing = False
            return None
        if type_ == P.ZERO:
            if self.enabled:
                return "busy"
            if not self.homing:
                return "not_homing"
            if self.bounds_set:
                return "bounds_set"
            for i in range(3):
                self.offset[i] += self.count(i)
            for a in self.axes:
                a.last_count = a.stall_ref = 0
            self.zeroed = True
            return None
        if type_ == P.SETPOINT:
            cd0, cd1, dur = P.struct.unpack("<iiH", body)
            reason = self._setpoint(cd0, cd1, dur)
            if reason is not None:
                self.refused_count += 1
            return reason
        if type_ == P.SET_BOUNDS:
            v = P.struct.unpack("<iiiiHH", body)
            return self._set_bounds(v[:4], v[4:])
        if type_ == P.ESTOP:
            self.latch(FAULT_ESTOP)
            return None
        if type_ == P.CLEAR_FAULT:
            if not self.homing:
                return "not_homing"
            if self.button_open:
                self.fault |= FAULT_STOP_BUTTON
                return "button_open"
            self.fault = 0
            return None
        if type_ == P.SET_TELEMETRY_RATE:
            hz = P.struct.unpack("<H", body)[0]
            if not TELEMETRY_MIN_HZ <= hz <= TELEMETRY_MAX_HZ:
                return "bad_value"
            self.tele_period_ms = 1000 // hz
            return None
        if type_ in (P.HEARTBEAT, P.GET_STATUS):
            return None
        return "unknown_type"

    def _enable(self) -> str | None:
        if not self.hello_ok:
            return "no_hello"
        if self.homing:
            return "homing"
        if not self.bounds_set:
            return "no_bounds"
        if self.button_open:
            self.latch(FAULT_STOP_BUTTON)
            return "button_open"
        if self.fault:
            return "fault_latched"
        if not self.enabled:
            c = (self.count(0), self.count(1))
            for i in (0, 1):
                if not self.bnd_q8[i][0] <= c[i] * 256 <= self.bnd_q8[i][1]:
                    return "limit"
            if current_calibrate(self.axes[0].cur) or current_calibrate(self.axes[1].cur):
                return "sense"
            for i, a in enumerate(self.axes):
                a.cmd_q16 = c[i] * 65536
                a.vel_q16 = 0
                a.target_q8 = a.ramp_start_q8 = a.ref_prev_q8 = c[i] * 256
                a.ramp_len = a.ramp_k = 0
                a.vcap_q16 = catchup_cap(0, 1)
                a.integ = 0
                a.stall_ms = 0
                a.stall_ref = c[i]
                a.demand = 0
            self.enabled = True
        return None

    def _set_bounds(self, cd: tuple[int, int, int, int], lim: tuple[int, int]) -> str | None:
        if self.enabled:
            return "busy"
        if self.bounds_set:
            return "bounds_set"
        if any(abs(x) > MAX_ABS_CDEG for x in cd):
            return "limit"
        q = [P.cdeg_to_q8(x, CPR[0] if i < 2 else CPR[1]) for i, x in enumerate(cd)]
        if cd[0] > cd[1] or cd[2] > cd[3]:
            return "bad_value"
        if any(x == 0 for x in lim):
            return "bad_value"
        if any(x > CURRENT_CEILING_MA for x in lim):
            return "limit"
        if any(not LIMIT_MIN_COUNTS * 256 <= x <= LIMIT_MAX_COUNTS * 256 for x in q):
            return "limit"
        self.bnd_q8 = [[q[0], q[1]], [q[2], q[3]]]
        self.ilim_ma = [int(lim[0]), int(lim[1])]
        self.bounds_set = True
        return None

    def _setpoint(self, cd0: int, cd1: int, dur: int) -> str | None:
        """handleSetpoint(): None if accepted, else the NACK reason."""
        if self.fault:
            return "fault_latched"
        if not self.enabled:
            return "not_enabled"
        if self.bo_axis >= 0:
            return "backoff"
        if dur == 0:
            dur = 1000 // SETPOINT_RATE_HZ
        if dur > SETPOINT_MAX_MS:
            return "bad_value"
        tq = []
        for i, cd in enumerate((cd0, cd1)):
            if abs(cd) > MAX_ABS_CDEG:
                return "limit"
            q = P.cdeg_to_q8(cd, CPR[i])
            if not LIMIT_MIN_COUNTS * 256 <= q <= LIMIT_MAX_COUNTS * 256:
                return "limit"
            if not self.bnd_q8[i][0] <= q <= self.bnd_q8[i][1]:
                return "limit"
            stepq = abs(q - self.axes[i].target_q8)
            if stepq * 1000 > VMAX_COUNTS_S * 256 * dur + 1000:
                return "velocity"
            tq.append(q)
        for a, q in zip(self.axes, tq):
            a.ramp_start_q8 = a.ref_prev_q8
            a.vcap_q16 = catchup_cap(q - a.target_q8, dur)   # the stream's own speed
            a.target_q8 = q
            a.ramp_len = dur
            a.ramp_k = 0
        return None

    # ---- the 1 kHz control tick (controlTick) -------------------------------------------------
    def control_tick(self) -> bool:
        """One control tick: safety checks, the command limiter and the PID per axis (each
        axis's ``duty`` is what the motor gets until the next tick). Returns whether a
        telemetry frame is due after this tick."""
        self.millis += 1
        self.loop_count = (self.loop_count + 1) & 0xFFFFFFFF
        c = (self.count(0), self.count(1))
        ev = [0, 0]
        for i, a in enumerate(self.axes):      # current sensing: the samples taken during the last tick
            raw_sum, n = self._sense(i)
            ev[i] = current_step(a.cur, raw_sum, n, a.duty, a.demand, c[i] == a.last_count, self.enabled,
                                 self.ilim_ma[i], a.vel_q16, min(abs(a.cmd_q16 - c[i] * 65536) >> 16, 65535))
            if self.enabled:
                self.peak_ma[i] = max(self.peak_ma[i], current_ma(a.cur))
        if ev[0] & I_OVER or ev[1] & I_OVER:
            self.over_ms += 1
        if self.button_open:
            self.latch(FAULT_STOP_BUTTON)
        if self.rx_quiet_ms < 60000:
            self.rx_quiet_ms += 1
        # (the back-off is the firmware's own bounded motion: it does not wait for the host)
        if self.enabled and self.bo_axis < 0 and self.rx_quiet_ms > WATCHDOG_MS:
            self.latch(FAULT_WATCHDOG)
        if self.enabled and abs(c[0]) > HARD_LIMIT_COUNTS:
            self.latch(FAULT_LIMIT_PSI)
        if self.enabled and abs(c[1]) > HARD_LIMIT_COUNTS:
            self.latch(FAULT_LIMIT_THETA)
        if self.enabled and self.bounds_set:
            for i in (0, 1):
                q = c[i] * 256
                if q > self.bnd_q8[i][1] + BOUNDS_TOL_COUNTS * 256 or q < self.bnd_q8[i][0] - BOUNDS_TOL_COUNTS * 256:
                    self.latch(FAULT_BOUNDS_PSI if i == 0 else FAULT_BOUNDS_THETA)
        if self.enabled:
            for i in (0, 1):
                if ev[i] & I_SENSE:
                    self.latch(FAULT_SENSE_PSI if i == 0 else FAULT_SENSE_THETA)
        if self.enabled and self.bo_axis < 0:
            for i in (0, 1):
                if ev[i] & I_TRIP:
                    self._start_backoff(i, c)
                    break
        elif self.enabled:                      # backing off: done once far enough back and under the limit
            back = (c[self.bo_axis] - self.bo_c0) * -self.bo_dir
            self.bo_ms += 1
            if self.bo_ms >= BACKOFF_MAX_MS or (back >= BACKOFF_MIN_COUNTS and not ev[self.bo_axis] & I_OVER):
                self.latch(FAULT_OVERLOAD_PSI if self.bo_axis == 0 else FAULT_OVERLOAD_THETA)
        for i, a in enumerate(self.axes):
            a.vel16 = pid_velocity(a.vel16, c[i] - a.last_count)
            a.last_count = c[i]
            if not self.enabled:
                a.hold(c[i])
                continue
            ref = a.target_q8
            if self.bo_axis >= 0:
                if self.bo_axis == i:
                    self.bo_ref_q8[i] -= self.bo_dir * BACKOFF_Q8
                ref = self.bo_ref_q8[i]
            elif a.ramp_k < a.ramp_len:
                a.ramp_k += 1
                num = (a.target_q8 - a.ramp_start_q8) * a.ramp_k
                ref = a.ramp_start_q8 + (num // a.ramp_len if num >= 0 else -((-num) // a.ramp_len))
            a.cmd_q16, a.vel_q16 = command_step(a.cmd_q16, a.vel_q16, ref, a.ref_prev_q8, *self.bnd_q8[i],
                                                VMAX_Q16 if self.bo_axis >= 0 else a.vcap_q16)
            a.ref_prev_q8 = ref
            e = a.cmd_q16 - c[i] * 65536
            if (a.vel_q16 == 0 and a.cmd_q16 == ref * 256 and a.ramp_k >= a.ramp_len and self.bo_axis < 0
                    and -IN_POSITION_Q16 <= e <= IN_POSITION_Q16):
                # at rest within half a count the worm gear holds the load unpowered, so drive
                # nothing (no integrator hunting between two counts)
                a.hold(c[i])
                continue
            cap = a.cur.cap                    # the anti-windup limit: the current limiter's cap
            a.demand, a.integ = pid_step(a.vel16, a.integ, e, a.vel_q16, cap)
            d = max(-cap, min(cap, a.demand))
            if abs(d) >= STALL_DUTY and c[i] == a.stall_ref:
                a.stall_ms += 1
                if a.stall_ms >= STALL_MS:
                    self.latch(FAULT_STALL_PSI if i == 0 else FAULT_STALL_THETA)
                    continue
            else:
                a.stall_ms = 0
                a.stall_ref = c[i]
            a.duty = d
        if not self.enabled:
            for a in self.axes:
                a.duty = 0
        self.tele_timer += 1
        if self.tele_timer >= self.tele_period_ms:
            self.tele_timer = 0
            return True
        return False

    def _start_backoff(self, i: int, c: tuple[int, int]) -> None:
        """startBackoff(): gimbal ``i`` reverses from where it is, the other stops where it is."""
        j = i ^ 1
        self.bo_axis = i
        push = self.axes[i].demand or self.axes[i].duty   # the servo's demand (the duty may be capped to 0)
        self.bo_dir = 1 if push >= 0 else -1
        a = self.axes[i]
        a.cmd_q16, a.vel_q16, a.integ = c[i] * 65536, 0, 0     # stop pushing: the command where the gimbal is
        a.ref_prev_q8 = self.bo_ref_q8[i] = c[i] * 256
        b = self.axes[j]                        # the other stops where it is (its command ran ahead, into the foot too)
        b.cmd_q16, b.vel_q16, b.integ = c[j] * 65536, 0, 0
        b.ref_prev_q8 = self.bo_ref_q8[j] = c[j] * 256
        self.bo_c0 = c[i]
        self.bo_ms = 0
        a.cur.cap = a.cur.lim = a.cur.brk = DUTY_MAX
        a.cur.over_ms = 0
        self.overloads += 1

    @property
    def backing_off(self) -> bool:
        return self.bo_axis >= 0

    @property
    def duties(self) -> tuple[int, int]:
        return self.axes[0].duty, self.axes[1].duty

    # ---- frames out -----------------------------------------------------------------------------
    def telemetry(self, host_time_s: float) -> Telemetry:
        """The TELEMETRY frame of now, as the host decodes it (``host_time_s``: when it arrives)."""
        c = (self.count(0), self.count(1), self.count(2))
        a0, a1 = self.axes
        tm = Telemetry(
            seq=self.tele_seq, t_s=self.millis / 1000.0,
            psi_deg=c[0] * 360.0 / CPR[0], theta_deg=c[1] * 360.0 / CPR[1], phi_deg=c[2] * 360.0 / CPR[2],
            psi_cmd_deg=(a0.cmd_q16 if self.enabled else c[0] * 65536) / 65536.0 * 360.0 / CPR[0],
            theta_cmd_deg=(a1.cmd_q16 if self.enabled else c[1] * 65536) / 65536.0 * 360.0 / CPR[1],
            duty=(a0.duty / 255.0, a1.duty / 255.0), fault=self.fault, enabled=self.enabled,
            loop_count=self.loop_count, counts=c, host_time_s=host_time_s,
            fault_names=fault_names(self.fault), zeroed=self.zeroed,
            current_a=(current_ma(a0.cur) / 1000.0, current_ma(a1.cur) / 1000.0), backoff=self.backing_off)
        self.tele_seq = (self.tele_seq + 1) & 0xFF
        return tm
