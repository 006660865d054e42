"""The firmware does not trust the host (issue #17, protocol 2): session token, strictly increasing
seq, per-session gimbal bounds, the acceleration limit of the 1 kHz command, the homing state, the
exclusive open of the port -- on the real firmware under the emulator, and on SimRig (which models
the same rules). Figures (measured accelerations, counters) are printed: ``pytest -s`` shows them.

The second sender here opens the emulator's pty with a plain ``os.open`` (no flock), as another
process that ignores pyserial's lock would; as root, TIOCEXCL does not stop it either.
"""
from __future__ import annotations

import math
import os
import random
import time

import numpy as np
import pytest

from hil import protocol as P
from hil.emulator_rig import EmulatorRig
from tests.helpers import Heartbeat, arm
from hil.base import RigError, RigRefused, bounds_for
from hil.serial_rig import SerialRig
from hil.sim_rig import AMAX_COUNTS_S2, AMAX_Q16, VMAX_Q16, SimRig, command_step
from hil.twin.firmware import VMAX_COUNTS_S, catchup_cap

AMAX_DPS2 = AMAX_COUNTS_S2 * 360.0 / 1440      # 180 deg/s^2, config.h
#: the firmware parser's counters of frames it could not read
ERRORS = ("bad_crc", "bad_cobs", "truncated", "unknown_type", "bad_length", "oversize")



class Intruder:
    """Another process's writes on the same port (plain open, no lock). As root TIOCEXCL does not
    stop the open; as another user it does (EBUSY) -- then the test lifts it for the moment of
    the open, to exercise the firmware's own checks all the same."""

    def __init__(self, port, rig=None):
        try:
            self.fd = os.open(port, os.O_WRONLY | os.O_NOCTTY)
        except OSError as exc:
            import errno
            import fcntl
            import termios
            if exc.errno != errno.EBUSY or rig is None:
                raise
            fcntl.ioctl(rig._ser.fileno(), termios.TIOCNXCL)
            try:
                self.fd = os.open(port, os.O_WRONLY | os.O_NOCTTY)
            finally:
                fcntl.ioctl(rig._ser.fileno(), termios.TIOCEXCL)

    def send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def close(self):
        os.close(self.fd)



def _forged_frames(token_guess: int, seq0: int = 1):
    """What the issue's intruder sent (SETPOINT +30/-30 deg), without / with a wrong token, and
    the commands that would have let it take over (ENABLE, HOME_BEGIN, ZERO, CLEAR_FAULT)."""
    out = []
    for k, tok in enumerate((0, token_guess)):
        s = seq0 + 10 * k
        out += [P.setpoint(s, 3000, -3000, 0, tok), P.setpoint(s + 1, 3000, -3000, 2000, tok),
                P.simple(P.ENABLE, s + 2, tok), P.simple(P.HOME_BEGIN, s + 3, tok),
                P.simple(P.ZERO, s + 4, tok), P.simple(P.CLEAR_FAULT, s + 5, tok),
                P.set_bounds(s + 6, (-4000, 4000), (-4000, 4000), (1500, 1500), tok), P.simple(P.HEARTBEAT, s + 7, tok)]
    return out


def _cmd_accel(tms):
    """Peak |second difference| of the firmware's commanded position in its telemetry (deg/s^2),
    on the firmware's own clock: its control-loop count (1 kHz ticks; millis() steps by 2 ms at
    times); also the peak commanded velocity (deg/s)."""
    t = np.array([x.loop_count for x in tms], float) / 1000.0
    p = np.array([[x.psi_cmd_deg, x.theta_cmd_deg] for x in tms])
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, p = t[keep], p[keep]
    v = np.diff(p, axis=0) / np.diff(t)[:, None]
    a = np.diff(v, axis=0) / (0.5 * (t[2:] - t[:-2]))[:, None]
    return np.abs(a).max(0), np.abs(v).max(0)


# =============================================================== emulator: the real firmware
def test_forged_frames_from_a_second_sender_are_refused_and_nothing_moves(rig):
    arm(rig)
    intruder = Intruder(rig.port, rig)
    try:
        before = rig.status()
        frames = _forged_frames(random.Random(1).getrandbits(32) or 1)
        with Heartbeat(rig):
            for f in frames:
                intruder.send(f)
                rig.clock.board_sleep(0.01)      # the board's own time: no burst to an emulator the OS stalled (H59)
            rig.clock.board_sleep(0.5)
            after = rig.status()
            tm = rig.next_telemetry()
            s = rig.truth()
    finally:
        intruder.close()
    refused = after.bad_token - before.bad_token
    broken = sum(getattr(after, k) - getattr(before, k) for k in ERRORS)
    print(f"\n[guard] forged frames sent {len(frames)}, refused (bad_token) {refused}, broken on the way {broken}; "
          f"psi {s['psi']:.3f} theta {s['theta']:.3f} deg (true), cmd {tm.psi_cmd_deg:.3f}/{tm.theta_cmd_deg:.3f}")
    assert broken == 0 and refused == len(frames)         # each one whole, and each one refused
    assert after.nacks == before.nacks                    # not answered
    assert tm.enabled and not tm.fault and tm.psi_cmd_deg == 0 and tm.theta_cmd_deg == 0
    assert abs(s["psi"]) < 0.2 and abs(s["theta"]) < 0.2
    assert after.setpoints_refused == before.setpoints_refused      # never reached the handler


def test_forged_heartbeats_do_not_feed_the_watchdog(rig):
    arm(rig)
    rig.heartbeat()
    intruder = Intruder(rig.port, rig)
    t0 = time.monotonic()
    try:
        for k in range(30):                                # 600 ms of a foreign "keep-alive"
            intruder.send(P.simple(P.HEARTBEAT, 10_000 + k, rig.token ^ 0x1))
            time.sleep(0.02)
    finally:
        intruder.close()
    tm = rig.next_telemetry()
    print(f"\n[guard] foreign heartbeats for {time.monotonic() - t0:.2f} s: faults {tm.fault_names}")
    assert "watchdog" in tm.fault_names and not tm.enabled


def test_a_hello_from_a_second_sender_does_not_take_over_a_running_session(rig):
    arm(rig)
    intruder = Intruder(rig.port, rig)
    try:
        with Heartbeat(rig):
            intruder.send(b"\x00" + P.hello(1))
            time.sleep(0.2)
            st = rig.status()                          # our session still answers
            tm = rig.next_telemetry()
    finally:
        intruder.close()
    print(f"\n[guard] HELLO while enabled: hello_busy {st.hello_busy}, session still {rig.session_no}")
    assert st.hello_busy == 1 and tm.enabled and not tm.fault
    rig.send_setpoint(0.3, 0.0, wait=True)


def test_a_hello_while_disabled_starts_a_new_session_and_the_host_notices(rig):
    """Taking over an idle rig is possible (a new session), but the old session's frames are
    refused from then on and the host says so instead of timing out (residual risk, PROTOCOL.md)."""
    intruder = Intruder(rig.port, rig)
    try:
        intruder.send(b"\x00" + P.hello(1))
        time.sleep(0.2)
    finally:
        intruder.close()
    with pytest.raises(RigError) as ei:
        rig.enable()
    print(f"\n[guard] after a foreign HELLO while disabled: {ei.value}")
    assert "another session" in str(ei.value)
    rig.handshake()                                        # ours again (a third session)
    assert rig.session_no == 3
    arm(rig, zero=False)


def test_an_estop_is_carried_out_whoever_sends_it(rig):
    arm(rig)
    intruder = Intruder(rig.port, rig)
    try:
        with Heartbeat(rig):
            intruder.send(P.simple(P.ESTOP, 1, 0))
            time.sleep(0.1)
            tm = rig.next_telemetry()
    finally:
        intruder.close()
    assert "estop" in tm.fault_names and not tm.enabled


def test_a_replayed_frame_is_refused(rig):
    arm(rig)
    with Heartbeat(rig):
        body = P.setpoint_body(500, -300, 500)               # +5 / -3 deg over 0.5 s
        seq = rig._send(P.SETPOINT, body)
        recorded = P.encode(P.SETPOINT, seq, body, rig.token)  # the exact bytes of that frame
        time.sleep(0.8)
        rig.send_setpoint(0.0, 0.0, 0.5, wait=True)            # back to neutral
        time.sleep(0.8)
        before = rig.status()
        rig.send_raw(recorded)                                 # replay (duplicate seq)
        rig.send_raw(P.encode(P.HEARTBEAT, seq + 1, b"", rig.token))   # an old seq, too
        time.sleep(0.6)
        after = rig.status()
        tm = rig.next_telemetry()
        s = rig.truth()
    print(f"\n[guard] replayed frames: stale_seq {after.stale_seq - before.stale_seq}; "
          f"true psi {s['psi']:.3f} theta {s['theta']:.3f} deg")
    assert after.stale_seq - before.stale_seq == 2
    assert tm.psi_cmd_deg == 0 and tm.theta_cmd_deg == 0
    assert abs(s["psi"]) < 0.2 and abs(s["theta"]) < 0.2


def test_setpoints_outside_the_session_bounds_are_refused_and_the_foot_stays_inside(rig):
    box = ((-5.0, 10.0), (-8.0, 6.0))
    arm(rig, *box)
    peak = [0.0, 0.0]
    refused = []
    with Heartbeat(rig):
        with pytest.raises(RigRefused) as ei:
            rig.send_setpoint(12.0, 0.0, 2.0, wait=True)       # inside +-40, outside the session box
        assert ei.value.reason == "limit"
        with pytest.raises(RigRefused) as ei:
            rig.send_setpoint(0.0, -8.5, 2.0, wait=True)
        assert ei.value.reason == "limit"
        # a stream at 30 deg/s that runs on past the box: followed up to the edge, refused beyond
        for k in range(1, 80):
            try:
                rig.send_setpoint(min(0.3 * k, 20.0), min(0.2 * k, 12.0))
            except RigRefused as exc:                         # limit, then velocity (the step
                refused.append(exc.reason)                    # from the last accepted target grows)
            s = rig.truth()
            peak = [max(peak[0], s["psi"]), max(peak[1], s["theta"])]
            time.sleep(0.01)
        time.sleep(0.8)
        s = rig.truth()
        peak = [max(peak[0], s["psi"]), max(peak[1], s["theta"])]
        tm = rig.next_telemetry()
    print(f"\n[guard] session box psi {box[0]} theta {box[1]} deg: peak true psi {peak[0]:.3f}, theta "
          f"{peak[1]:.3f} deg; resting at {tm.psi_deg:.2f}/{tm.theta_deg:.2f}; stream refusals seen "
          f"{len(refused)} ({', '.join(sorted(set(refused)))})")
    assert refused and refused[0] == "limit" and set(refused) <= {"limit", "velocity"}
    assert peak[0] <= box[0][1] + 0.3 and peak[1] <= box[1][1] + 0.3     # encoder step 0.25 deg
    assert tm.psi_cmd_deg <= box[0][1] and tm.theta_cmd_deg <= box[1][1] and not tm.fault


def test_enable_refused_with_the_gimbals_outside_the_session_bounds(rig):
    arm(rig)
    with Heartbeat(rig):
        rig.move_to(8.0, 0.0, speed_dps=20.0)
    rig.disable()
    rig.handshake()                                       # a new session, the gimbals at psi 8 deg
    rig.set_bounds((-5.0, 5.0), (-5.0, 5.0))
    with pytest.raises(RigRefused) as ei:
        rig.enable()
    assert ei.value.reason == "limit"


def test_a_high_acceleration_stream_is_followed_at_the_compiled_limit(rig):
    """The issue's case: a plan made with 1e5 deg/s^2 (a ruckig move 0 -> 10 deg), and a worse one:
    +-40 deg/s reversals every 10 samples (8000 deg/s^2 asked). The firmware's command, measured
    from its telemetry, accelerates at no more than AMAX (180 deg/s^2)."""
    from ankle_ocp.limits import RigLimits
    from ankle_ocp.moves import GimbalState, move_to

    lim = RigLimits(max_velocity_dps=(40.0, 40.0), max_acceleration_dps2=(1e5, 1e5),
                    max_jerk_dps3=(1e8, 1e8))
    mv = move_to(GimbalState.at_rest([0.0, 0.0]), GimbalState.at_rest([10.0, -10.0]), lim, 0.01)
    bang = np.cumsum([0.4 if (k // 10) % 2 == 0 else -0.4 for k in range(120)])  # +-40 deg/s, 100 ms
    pos = np.vstack([mv.pos[1:], np.repeat(mv.pos[-1:], 60, axis=0),
                     np.column_stack([10.0 + bang, -10.0 - bang])])
    asked_v = np.diff(np.vstack([[0, 0], pos]), axis=0) / 0.01
    asked_a = np.abs(np.diff(asked_v, axis=0)).max() / 0.01
    arm(rig)
    rig.drain_telemetry()
    clock = rig.clock                       # the board's time (simavr is slower than real time on a slow machine)
    t0 = clock.now()
    for k, (p, q) in enumerate(pos):
        rig.send_setpoint(float(p), float(q))
        clock.sleep_until(t0 + (k + 1) * 0.01)
    for _ in range(40):
        rig.heartbeat()
        clock.sleep(0.01)
    tms = rig.drain_telemetry()
    st = rig.status()
    assert not tms[-1].fault and tms[-1].enabled
    acc, vel = _cmd_accel(tms)
    counts = np.array([x.counts[:2] for x in tms], float) * 0.25
    # the limiter's cost: the 1 kHz loop keeps its rate under motion (firmware clock)
    loop_hz = (tms[-1].loop_count - tms[0].loop_count) / (tms[-1].t_s - tms[0].t_s)
    print(f"\n[guard] stream asked for {asked_a:.0f} deg/s^2 (peak sample-to-sample); firmware command "
          f"peak |a| psi {acc[0]:.1f}, theta {acc[1]:.1f} deg/s^2 (limit {AMAX_DPS2:g}); peak |v| "
          f"{vel[0]:.1f}/{vel[1]:.1f} deg/s; measured span psi {counts[:, 0].min():.2f}..{counts[:, 0].max():.2f} deg; "
          f"control loop {loop_hz:.1f} Hz, longest tick {st.max_tick_us} us")
    assert loop_hz >= 950.0          # (547 Hz before the limiter was made cheap; input bursts after a
                                     # host stall cost ticks, so not 1000 on a loaded machine)
    assert asked_a > 5000
    assert (acc <= AMAX_DPS2 * 1.01).all(), acc
    assert (acc >= AMAX_DPS2 * 0.9).all(), acc               # it really ran at the limit
    assert (vel <= 45.0 * 1.01).all()


def _late_stream(send, wait, v_dps=20.0, stall_s=0.08, burst=8):
    """Both gimbals at 20 deg/s (reached and left at 100 deg/s^2, within the firmware's 180), streamed
    on time, except that after 0.4 s the host is silent for ``stall_s`` (off the CPU) and then sends
    the ``burst`` setpoints it owes back to back: the firmware's reference is that many steps behind."""
    v = np.concatenate([np.linspace(0.0, v_dps, 21)[1:], np.full(60 + burst, v_dps), np.linspace(v_dps, 0.0, 21)[1:],
                        np.zeros(60)])
    x = np.cumsum(v * 0.01)
    for k, xk in enumerate(x):
        send(float(xk))
        if k == 40:
            wait(stall_s)
        if not 40 <= k < 40 + burst:
            wait(0.01)
    return float(x[-1])


def test_a_late_stream_is_caught_up_at_about_its_own_speed_on_the_real_firmware(rig):
    """A 20 deg/s stream that stalls for 80 ms and then sends its 8 late setpoints at once: the real
    firmware's command catches up at no more than the stream's speed plus 1 deg/s (21 deg/s), not at
    VMAX. Safety H49."""
    arm(rig)
    rig.drain_telemetry()
    t0 = [rig.clock.now()]

    def wait(dt):
        t0[0] += dt
        rig.clock.sleep_until(t0[0])
    end = _late_stream(lambda x: rig.send_setpoint(x, -x), wait)
    for _ in range(300):                 # a host the OS held longer than the stall owes more: it ends later
        if abs(rig.telemetry().psi_cmd_deg - end) < 0.01:
            break
        rig.heartbeat()
        rig.clock.sleep(0.01)
    rig.clock.sleep(0.05)
    tms = [x for x in rig.drain_telemetry() if x.enabled]
    assert not tms[-1].fault
    acc, vel = _cmd_accel(tms)
    print(f"\n[late stream] firmware command peak |v| {vel[0]:.1f}/{vel[1]:.1f} deg/s after a burst of 8 late "
          f"setpoints of a 20 deg/s stream (allowed 20 + 1 = 21)")
    assert (vel <= 20.0 + 1.0 + 1.5).all(), vel               # + telemetry's 10 ms differencing of 0.25 deg counts
    assert (vel >= 20.5).all()                                # it did catch up, faster than the stream
    assert abs(tms[-1].psi_cmd_deg - end) < 0.05 and abs(tms[-1].theta_cmd_deg + end) < 0.05


def test_a_catch_up_burst_of_8_setpoints_reaches_the_real_firmware_whole(rig):
    """After an 80 ms stall the host sends the 8 setpoints it owes back to back (H49): the firmware
    parses every one (none broken in its receive ring) and its command reaches the last. Safety H59:
    firmware 0.8.0 lost frames in bursts of 12 and more (benchmarks/receive_throughput.py)."""
    arm(rig)
    with Heartbeat(rig):
        for burst in range(3):
            rig.clock.board_sleep(0.3)              # the board's own time: it has read the burst, however stalled
            before = rig.status()
            for k in range(8):
                rig.send_setpoint(0.1 * (burst * 8 + k + 1), 0.0)
            rig.clock.board_sleep(0.3)
            after = rig.status()
            lost = {k: getattr(after, k) - getattr(before, k) for k in ERRORS if getattr(after, k) != getattr(before, k)}
            assert not lost and after.setpoints_refused == before.setpoints_refused, (burst, lost)
        tm = rig.next_telemetry()
    assert not tm.fault and abs(tm.psi_cmd_deg - 2.4) < 0.01, tm


def test_sim_a_late_stream_is_caught_up_at_about_its_own_speed(sim):
    """The twin's firmware, the same stream: the command's peak velocity stays within the stream's
    speed plus 1 deg/s, the reference never passes the newest target, and it ends there."""
    arm(sim)
    tms = []

    def wait(dt):
        sim.advance(dt)
        tms.extend(sim.drain_telemetry())
    end = _late_stream(lambda x: sim.send_setpoint(x, -x), wait)
    acc, vel = _cmd_accel([x for x in tms if x.enabled])
    print(f"\n[late stream sim] command peak |v| {vel[0]:.1f}/{vel[1]:.1f} deg/s (allowed 21)")
    assert (vel <= 20.0 + 1.0 + 0.5).all() and (vel >= 20.5).all(), vel
    cmd = np.array([x.psi_cmd_deg for x in tms if x.enabled])
    assert cmd.max() <= end + 0.01 and abs(cmd[-1] - end) < 0.01      # (centi-degrees to counts x 256)


def test_the_issues_run_planned_with_1e5_deg_s2_is_carried_out_at_the_limit(emulator_built):
    """Issue #17: ``run --rig-config`` with 1e5 deg/s^2 carried out 2,870 deg/s^2. The same kind of
    plan through the executor now runs with the firmware's command at <= 180 deg/s^2."""
    from ankle_ocp.model import PatientModel
    from hil.executor import run_plan
    from ankle_ocp.limits import RigLimits
    from trajectories.planner import plan_protocol
    from trajectories.protocol import Protocol

    axes = (12.0, 75.0, 38.0, 26.0)
    lim = RigLimits(max_velocity_dps=(30.0, 30.0), max_acceleration_dps2=(1e5, 1e5), max_jerk_dps3=(1e8, 1e8))
    proto = Protocol.from_dict({"rest_s": 0.3, "rom_deg": {"df": 20, "pf": 50, "inv": 35, "ev": 15},
                                "exercise": [{"kind": "dfpf", "df_deg": 8, "pf_deg": 10, "reps": 2,
                                              "max_speed_dps": 30}]})
    plan = plan_protocol(PatientModel(*axes), proto, lim)
    g = np.asarray(plan.gimbal, float)[:, :2]
    asked = np.abs(np.diff(g, n=2, axis=0)).max(0) / 0.01 ** 2
    r = EmulatorRig(sim_axes=axes)
    rep = run_plan(r, plan, lim, None, echo=None)
    tms = [x for x in r.drain_telemetry() if x.enabled]
    acc, vel = _cmd_accel(tms)
    print(f"\n[guard] plan asks up to {asked[0]:.0f}/{asked[1]:.0f} deg/s^2 (psi/theta, sample to sample); "
          f"firmware command peak |a| {acc[0]:.1f}/{acc[1]:.1f} deg/s^2, peak |v| {vel[0]:.1f}/{vel[1]:.1f} deg/s; "
          f"run completed {rep.completed}, tracking RMS {rep.rms_tracking_deg:.3f} peak {rep.peak_tracking_deg:.3f} deg")
    assert asked.max() > 1000
    assert (acc <= AMAX_DPS2 * 1.01).all() and (vel <= 45.0 * 1.01).all()


def test_zero_and_clear_fault_only_in_the_homing_state(rig):
    codes = {}
    for name, fn in (("zero", rig.zero), ("clear_fault", rig.clear_fault)):
        with pytest.raises(RigRefused) as ei:
            fn()
        codes[name] = ei.value.reason
    with rig.homing():
        rig.zero()
        rig.clear_fault()
        with pytest.raises(RigRefused) as ei:
            rig.enable()                                  # no motion while homing
        codes["enable in homing"] = ei.value.reason
    rig.set_bounds((-10, 10), (-10, 10))
    with rig.homing():
        with pytest.raises(RigRefused) as ei:
            rig.zero()                                    # the bounds are in this zero's frame
        codes["zero after bounds"] = ei.value.reason
    rig.enable()
    with pytest.raises(RigRefused) as ei:
        rig.home_begin()
    codes["home_begin enabled"] = ei.value.reason
    print(f"\n[guard] refusals: {codes}")
    assert codes == {"zero": "not_homing", "clear_fault": "not_homing", "enable in homing": "homing",
                     "zero after bounds": "bounds_set", "home_begin enabled": "busy"}


def test_set_bounds_rules(rig):
    codes = {}
    with pytest.raises(RigRefused) as ei:
        rig.enable()
    codes["enable before bounds"] = ei.value.reason
    for name, box in (("wider than compiled psi", ((-40.5, 10.0), (-5.0, 5.0))),
                      ("wider than compiled theta", ((-5.0, 5.0), (-5.0, 41.0))),
                      ("beyond 180 deg", ((-5.0, 5.0), (-5.0, 250.0))),
                      ("min > max", ((5.0, -5.0), (-5.0, 5.0)))):
        with pytest.raises(RigRefused) as ei:
            rig.set_bounds(*box)
        codes[name] = ei.value.reason
    for name, lim in (("current limit above the ceiling", (1.6, 0.8)), ("current limit 0 mA", (0.8, 0.0004))):
        with pytest.raises(RigRefused) as ei:
            rig.set_bounds((-5.0, 5.0), (-5.0, 5.0), current_limit_a=lim)
        codes[name] = ei.value.reason
    for lim in (-0.5, 0.0, float("nan")):                 # the host refuses a non-positive limit itself
        with pytest.raises(RigError, match="positive number of amperes"):
            rig.set_bounds((-5.0, 5.0), (-5.0, 5.0), current_limit_a=lim)
    rig.set_bounds((-40.0, 40.0), (-40.0, 40.0), current_limit_a=rig.info.current_ceiling_a)   # the compiled limits: fine
    with pytest.raises(RigRefused) as ei:
        rig.set_bounds((-1.0, 1.0), (-1.0, 1.0))
    codes["second"] = ei.value.reason
    print(f"\n[guard] SET_BOUNDS refusals: {codes}")
    assert codes == {"enable before bounds": "no_bounds", "wider than compiled psi": "limit",
                     "wider than compiled theta": "limit", "beyond 180 deg": "limit",
                     "min > max": "bad_value", "current limit above the ceiling": "limit",
                     "current limit 0 mA": "bad_value", "second": "bounds_set"}
    rig.enable()
    assert rig.next_telemetry().enabled


def test_exclusive_open_refuses_a_second_opener(rig):
    other = SerialRig(rig.port, connect_timeout_s=0.5)
    with pytest.raises(RigError) as ei:
        other.connect()
    msg = str(ei.value)
    print(f"\n[guard] second opener: {msg}")
    assert "busy" in msg and rig.port in msg and f"this process {os.getpid()}" in msg
    rig.heartbeat()
    assert rig.status().bad_token == 0                   # nothing reached the firmware


# =============================================================== SimRig: the same rules in Python
@pytest.fixture
def sim():
    r = SimRig(realtime=False)
    r.connect()
    yield r
    r.close()


def _hold(sim, t_s):
    for _ in range(int(round(t_s / 0.02))):
        sim.heartbeat()
        sim.advance(0.02)


def test_sim_forged_and_replayed_frames_are_refused(sim):
    arm(sim)
    body = P.setpoint_body(500, -300, 500)
    sim.send_setpoint(5.0, -3.0, 0.5)
    replay = P.encode(P.SETPOINT, sim._host_seq, body, sim.token)
    _hold(sim, 0.8)
    sim.send_setpoint(0.0, 0.0, 0.5)
    _hold(sim, 0.8)
    forged = _forged_frames(sim.token ^ 0x55)
    for f in forged:
        sim.send_raw(f)
        sim.heartbeat()
        sim.advance(0.01)
    sim.send_raw(replay)
    _hold(sim, 0.6)
    st = sim.status()
    tm = sim.telemetry()
    print(f"\n[guard sim] bad_token {st.bad_token}, stale_seq {st.stale_seq}, cmd {tm.psi_cmd_deg}/{tm.theta_cmd_deg}")
    assert st.bad_token == len(forged) and st.stale_seq == 1
    assert tm.enabled and tm.psi_cmd_deg == 0 and tm.theta_cmd_deg == 0 and tm.psi_deg == 0
    # foreign heartbeats do not feed the watchdog
    for k in range(30):
        sim.send_raw(P.simple(P.HEARTBEAT, 10_000 + k, 0))
        sim.advance(0.01)
    assert "watchdog" in sim.telemetry().fault_names


def test_sim_hello_rules(sim):
    arm(sim)
    sim.send_raw(P.hello(1))                   # ignored while enabled
    sim.heartbeat()
    sim.advance(0.02)
    assert sim.status().hello_busy == 1 and sim.telemetry().enabled
    sim.disable()
    sim.send_raw(P.hello(2))                   # while disabled: a new session, ours is over
    with pytest.raises(RigError, match="refused the frame"):
        sim.enable()
    sim.connect()                              # a new session of ours
    arm(sim, zero=False)


def test_sim_session_bounds_and_the_bounds_fault(sim):
    arm(sim, (-5.0, 10.0), (-8.0, 6.0))
    with pytest.raises(RigRefused) as ei:
        sim.send_setpoint(12.0, 0.0, 2.0, wait=True)
    assert ei.value.reason == "limit"
    sim.move_to(9.0, 5.0, speed_dps=20.0)
    # the plant pushed out of the box (the firmware cannot have commanded it): fault, motors off
    sim.plant.gimbals[0].q = math.radians(11.5)
    sim.plant.gimbals[0].th = sim.plant.gimbals[0].q * 548.0
    sim.advance(0.01)
    tm = sim.telemetry()
    print(f"\n[guard sim] measured psi {tm.psi_deg} deg outside [-5, 10] + 1: {tm.fault_names}")
    assert "bounds_psi" in tm.fault_names and not tm.enabled


def test_sim_high_acceleration_stream_followed_at_the_limit(sim):
    arm(sim)
    tms = []
    x = 0.0
    for k in range(200):
        x += 0.4 if (k // 10) % 2 == 0 else -0.4
        sim.send_setpoint(x, -x)
        sim.advance(0.01)
        tms += sim.drain_telemetry()
    acc, vel = _cmd_accel(tms)
    print(f"\n[guard sim] +-40 deg/s reversals: command peak |a| {acc[0]:.1f}/{acc[1]:.1f} deg/s^2 "
          f"(limit {AMAX_DPS2:g}), peak |v| {vel[0]:.1f} deg/s")
    assert (acc <= AMAX_DPS2 * 1.01).all() and (acc >= AMAX_DPS2 * 0.9).all()


def test_sim_homing_and_bounds_rules(sim):
    codes = {}
    for name, fn in (("zero", sim.zero), ("clear_fault", sim.clear_fault), ("enable", sim.enable)):
        with pytest.raises(RigRefused) as ei:
            fn()
        codes[name] = ei.value.reason
    with pytest.raises(RigRefused) as ei:
        sim.set_bounds((-41.0, 0.0), (0.0, 1.0))
    codes["wide"] = ei.value.reason
    for name, lim in (("current above the ceiling", 1.51), ("current 0 mA", 0.0004)):
        with pytest.raises(RigRefused) as ei:
            sim.set_bounds((-4.0, 4.0), (-4.0, 4.0), current_limit_a=lim)
        codes[name] = ei.value.reason
    sim.set_bounds((-40.0, 40.0), (-40.0, 40.0))
    with pytest.raises(RigRefused) as ei:
        sim.set_bounds((-1.0, 1.0), (-1.0, 1.0))
    codes["second"] = ei.value.reason
    with pytest.raises(RigRefused) as ei, sim.homing():
        sim.zero()
    codes["zero after bounds"] = ei.value.reason
    assert codes == {"zero": "not_homing", "clear_fault": "not_homing", "enable": "no_bounds",
                     "wide": "limit", "current above the ceiling": "limit", "current 0 mA": "bad_value",
                     "second": "bounds_set", "zero after bounds": "bounds_set"}


def test_command_limiter_properties():
    """command_step (the firmware's limiter, bit for bit): for random references and stream caps,
    |v| <= VMAX and the cap (or braking by AMAX from above it), |dv| <= AMAX every tick, never outside
    the bounds, and at rest on a resting reference."""
    rng = random.Random(5)
    lo, hi = -80 * 256, 40 * 256
    worst_a = clamps = 0
    for trial in range(40):
        cmd, vel, ref_prev = 0, 0, 0
        ref, cap = 0, None
        for k in range(60000):                               # (at 2 deg/s a step of 50 deg lands in 25 s)
            if k >= 3000 and vel == 0 and cmd == ref_prev * 256:
                break
            if k % rng.choice([5, 10, 50, 200]) == 0 and k < 3000:
                ref = rng.randint(-120 * 256, 80 * 256)      # steps, some beyond the bounds
                cap = None if trial % 2 else catchup_cap(rng.randint(0, 461), 10)
            r = max(lo, min(hi, ref))                         # (the firmware refuses those)
            c2, v2 = command_step(cmd, vel, r, ref_prev, lo, hi, cap)
            assert abs(v2) <= VMAX_Q16 and lo * 256 <= c2 <= hi * 256
            assert cap is None or abs(v2) <= max(cap, abs(vel) - AMAX_Q16)
            worst_a = max(worst_a, abs(v2 - vel))
            clamps += c2 in (lo * 256, hi * 256) and v2 == 0 and abs(vel) > AMAX_Q16
            cmd, vel, ref_prev = c2, v2, r
        assert vel == 0 and cmd == ref_prev * 256, (trial, cmd, ref_prev * 256, vel)
    print(f"\n[guard] limiter: worst |dv| {worst_a} of AMAX {AMAX_Q16} (q16/tick^2), hard clamps {clamps}")
    assert worst_a <= AMAX_Q16 and clamps == 0


def test_bounds_for():
    g = np.array([[1.0, -2.0], [5.0, 3.0], [-4.0, 0.5]])
    assert bounds_for(g, 2.0) == ((-6.0, 7.0), (-4.0, 5.0))
    assert bounds_for(g * 10, 2.0, clip=((-40, 40), (-40, 40))) == ((-40.0, 40.0), (-22.0, 32.0))


def test_c_limiter_matches_sim_bit_for_bit():
    """hp_command_step (hilproto.c, the firmware's limiter, compiled natively) against
    hil.sim_rig.command_step on 40k ticks of random references: identical every tick."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run(["make", "-s", "-C", str(root / "hil"), "test-parser"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rng = random.Random(11)
    lines, want = [], []
    for trial in range(20):
        lo, hi = sorted(rng.sample(range(-160 * 256, 160 * 256), 2))
        cmd, vel, ref_prev = (lo + hi) // 2 * 256, 0, (lo + hi) // 2
        ref, cap = ref_prev, None
        for k in range(2000):
            if k % rng.choice([1, 7, 10, 60, 300]) == 0:
                ref = rng.randint(lo, hi) if rng.random() < 0.5 else max(lo, min(hi, ref + rng.randint(-300, 300)))
                cap = None if trial % 3 == 0 else catchup_cap(rng.randint(-470, 470), rng.choice([1, 10, 10, 100]))
            lines.append(f"M {cmd} {vel} {ref} {ref_prev} {lo} {hi}" + ("" if cap is None else f" {cap}"))
            cmd, vel = command_step(cmd, vel, ref, ref_prev, lo, hi, cap)
            want.append(f"M {cmd} {vel}")
            ref_prev = ref
    caps = [(rng.randint(-12000, 12000), rng.choice([1, 2, 10, 100, 1000, 60000])) for _ in range(300)]
    caps = [(s, d) for s, d in caps if abs(s) <= VMAX_COUNTS_S * 256 * d // 1000 + 1]   # steps the firmware accepts
    lines += [f"A {s} {d}" for s, d in caps]
    want += [f"A {catchup_cap(s, d)}" for s, d in caps]
    out = subprocess.run([str(root / "hil" / "build" / "test" / "test_parser")], input="\n".join(lines) + "\n",
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    got = out.stdout.splitlines()
    diff = [i for i, (a, b) in enumerate(zip(got, want)) if a != b]
    print(f"\n[guard] C limiter vs SimRig: {len(want)} ticks and caps, {len(diff)} differ")
    assert len(got) == len(want) and not diff, (lines[diff[0]], got[diff[0]], want[diff[0]]) if diff else None
