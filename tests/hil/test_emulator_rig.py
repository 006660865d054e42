"""Hardware-in-the-loop: the real firmware on the simavr emulator with the simulated plant.

The emulator and firmware are built once per session (``make -C hil emulator``); each test starts
its own emulator process (~50 ms) so faults latched by one test cannot leak into the next.
Ground truth (true angles, motor voltages) comes from the emulator's control channel, never from
the firmware's own telemetry.
"""
from __future__ import annotations

import math
import random
import subprocess
import time

import numpy as np
import pytest

from hil import protocol as P
from hil.emulator_rig import EmulatorRig
from tests.helpers import Heartbeat, arm
from hil.base import RigError, RigRefused, RigVersionMismatch



def clear_and_enable(rig):
    with rig.homing():                       # CLEAR_FAULT only in the homing state
        rig.clear_fault()
    rig.enable()



def _wait_for(pred, timeout, period=0.003):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(period)
    return None


# ------------------------------------------------------------------ emulator plumbing
def test_kinematics_reference_values(emulator_built):
    ref = {(-10, -10): (-8.7421, 14.7154, -17.7063), (-10, 10): (10.6629, 5.3908, 13.7476),
           (10, -10): (-8.9721, -7.6879, -11.9236), (10, 10): (11.7462, -17.4982, 20.6229),
           (5, 0): (0.1378, -5.6331, 1.5969), (0, -5): (-4.7131, 2.0017, -7.6832)}
    out = subprocess.run([str(emulator_built), "--selftest-kinematics", "--sim-axes",
                          "10,79,42,22"], capture_output=True, text=True, timeout=10).stdout
    rows = [ln.split() for ln in out.splitlines()]
    assert len(rows) == 6
    for r in rows:
        psi, theta, phi, a, b, reach = map(float, r)
        assert np.allclose((phi, a, b), ref[(psi, theta)], atol=2e-4), r
        assert reach == 1


def test_real_time_pace_and_telemetry_rate(rig):
    rig.drain_telemetry()
    sim0, t0 = rig.truth()["t"], time.monotonic()
    time.sleep(1.0)
    tms = rig.drain_telemetry()
    sim1, wall = rig.truth()["t"], time.monotonic() - t0
    # Paced to the wall clock rather than free-running (simavr alone runs many times real time);
    # loose, because a loaded CI machine slows the emulator at times. The pace on a quiet machine
    # (1.00x) is a benchmark figure (benchmarks/hil.py).
    assert 0.7 <= (sim1 - sim0) / wall <= 1.1
    # Rates in device time are exact properties of the firmware, immune to host load.
    fw_dt = tms[-1].t_s - tms[0].t_s
    rate = (len(tms) - 1) / fw_dt
    assert 95 <= rate <= 105, rate                                 # 100 Hz telemetry (>= 50 Hz)
    loops = tms[-1].loop_count - tms[0].loop_count
    assert 0.98 * 1000 <= loops / fw_dt <= 1.02 * 1000          # 1 kHz control loop
    assert 0.5 <= rig.truth()["speed"] <= 1.1           # the emulator's own meter (0.5 s window)


# ------------------------------------------------------------------ (a) handshake
def test_handshake_reports_firmware(rig):
    info = rig.info
    assert info.protocol_version == P.PROTOCOL_VERSION
    assert info.firmware_version == "0.8.1" and info.current_ceiling_a == 1.5
    assert info.counts_per_rev == (1440, 1440, 4096)
    assert info.control_rate_hz == 1000
    assert info.limit_deg == ((-40.0, 40.0), (-40.0, 40.0))
    assert info.max_velocity_dps == (45.0, 45.0)
    assert info.max_acceleration_dps2 == (180.0, 180.0)
    assert rig.token != 0 and rig.session_no == 1
    assert info.backend.startswith("emulator:/dev/")


def test_version_mismatch_is_reported(emulator_built):
    r = EmulatorRig(protocol_version=2)               # a protocol-2 host (the HELLO is the same)
    with pytest.raises(RigVersionMismatch) as ei:
        r.connect()
    msg = str(ei.value)
    assert "firmware 0.8.1 speaks protocol 3" in msg and "host speaks protocol 2" in msg
    assert r.proc is None  # the emulator was shut down


def test_enable_refused_after_mismatched_hello(rig):
    rig.send_raw(P.hello(77, version=9))
    time.sleep(0.05)
    # the mismatched HELLO ended the session: its token is refused (no reply), no motion
    rig.reply_timeout_s = 0.15
    with pytest.raises(RigError) as ei:
        rig.enable()
    assert "no reply" in str(ei.value)
    assert not rig.next_telemetry().enabled
    # a matching HELLO (a new session) restores it
    rig.handshake()
    assert rig.session_no == 2
    arm(rig, zero=False)
    assert rig.next_telemetry().enabled


# ------------------------------------------------------------------ (b-lite) tracking
def test_sine_tracking(rig):
    arm(rig)
    rig.drain_telemetry()
    f, amp, dt = 0.5, 5.0, 0.01
    ref_t, ref = [], []
    clock = rig.clock                       # the board's time: telemetry's host_time_s is on it too
    t0 = clock.now()
    for k in range(301):
        t = k * dt
        p, q = amp * math.sin(2 * math.pi * f * t), -amp * math.sin(2 * math.pi * f * t)
        rig.send_setpoint(p, q)
        ref_t.append(clock.now())
        ref.append((p, q))
        clock.sleep_until(t0 + (k + 1) * dt)
    tms = rig.drain_telemetry()
    truth = rig.truth()
    tm = tms[-1]
    assert not tm.fault and tm.enabled
    # firmware's own view: measured vs its interpolated command
    e = np.array([[x.psi_deg - x.psi_cmd_deg, x.theta_deg - x.theta_cmd_deg] for x in tms])
    rms, peak = np.sqrt((e ** 2).mean(0)), np.abs(e).max(0)
    assert (rms <= 0.5).all() and (peak <= 1.5).all(), (rms, peak)
    # end to end: measured vs the host's reference, allowing for a transport delay <= 100 ms
    ref_t, ref = np.array(ref_t), np.array(ref)
    ht = np.array([x.host_time_s for x in tms])
    meas = np.array([[x.psi_deg, x.theta_deg] for x in tms])
    best = None
    for lag in np.arange(0.0, 0.101, 0.002):          # transport delay; loose for a loaded host
        r = np.column_stack([np.interp(ht - lag, ref_t, ref[:, i]) for i in (0, 1)])
        m = (ht - lag > ref_t[0]) & (ht - lag < ref_t[-1])
        err = meas[m] - r[m]
        cand = (np.sqrt((err ** 2).mean(0)).max(), np.abs(err).max(), lag)
        best = cand if best is None or cand[0] < best[0] else best
    assert best[0] <= 0.5 and best[1] <= 1.5, best
    assert meas[:, 0].max() > 4.5 and meas[:, 0].min() < -4.5          # it really moved
    # telemetry agrees with the plant's ground truth (encoder resolution 0.25 deg / 0.088 deg), at
    # rest: the stream ends at 15.7 deg/s and the command brakes at the firmware's acceleration
    # limit (protocol 2), so the gimbals still move for ~0.1 s and two samples would differ in time
    for _ in range(25):
        rig.heartbeat()
        time.sleep(0.02)
    tm = rig.next_telemetry()
    truth = rig.truth()
    assert abs(tm.psi_deg - truth["psi"]) <= 0.3 and abs(tm.theta_deg - truth["theta"]) <= 0.3
    assert abs(tm.phi_deg - truth["phi"]) <= 0.15


# ------------------------------------------------------------------ (c) host goes silent
def test_host_silence_stops_motors_within_250ms(rig):
    arm(rig)
    rig.send_setpoint(20.0, -15.0, duration_s=2.0, wait=True)     # a long, slow move
    for _ in range(25):                                          # 0.5 s of valid frames
        rig.heartbeat()
        time.sleep(0.02)
    rig.heartbeat()
    moving = rig.truth()      # same 1 ms emulator poll as the heartbeat: sim time of the last frame
    t_last_sim = moving["t"]
    assert abs(moving["v_psi"]) > 1.0 and abs(moving["w_psi"]) > 3.0, moving
    # now silence; watch the plant's motor voltages
    stopped = _wait_for(lambda: (lambda s: s if s["v_psi"] == 0 and s["v_theta"] == 0 else None)(
        rig.truth()), timeout=1.0, period=0.002)
    assert stopped is not None, "motors still powered 1 s after the host went silent"
    dt_sim = stopped["t"] - t_last_sim                   # device time, immune to host load
    assert dt_sim <= 0.25, dt_sim
    assert dt_sim >= 0.19                                # it was the 200 ms watchdog, not luck
    # the host sees the latched fault in the next telemetry frames (10 ms period + link delay)
    tm = _wait_for(lambda: (lambda t: t if t.fault else None)(rig.next_telemetry()), 1.0)
    assert tm is not None and "watchdog" in tm.fault_names and not tm.enabled
    time.sleep(0.3)
    s = rig.truth()
    assert s["v_psi"] == 0 and s["v_theta"] == 0 and s["w_psi"] == 0 and s["w_theta"] == 0
    with pytest.raises(RigRefused) as ei:                # latched until CLEAR_FAULT
        rig.enable()
    assert ei.value.reason == "fault_latched"
    with pytest.raises(RigRefused) as ei:                # ... which needs the homing state
        rig.clear_fault()
    assert ei.value.reason == "not_homing"
    clear_and_enable(rig)
    assert rig.next_telemetry().fault == 0


def test_emulator_stalled_by_the_os_does_not_fake_a_watchdog(rig):
    """A stall of the emulator process (a loaded machine deschedules it) must not turn a host gap that
    is harmless in real time into a silence in the firmware's time. The emulator used to race to
    catch up on a deficit of up to 250 ms, at ~3.6x real time here: an 80 ms host gap during the race
    then lasted ~290 ms for the firmware, past its 200 ms watchdog, and acquisitions stopped on a false
    WATCHDOG fault (emulator sessions and CI, session 8). Both hiccups happen together when the
    machine is busy; here they are made on purpose."""
    import os
    import signal

    arm(rig)
    for _ in range(3):
        for _ in range(5):                                     # regular frames, 20 ms apart
            rig.heartbeat()
            time.sleep(0.02)
        os.kill(rig.proc.pid, signal.SIGSTOP)                  # the OS takes the emulator's core away
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.2:                     # the host keeps sending (buffered)
            rig.heartbeat()
            time.sleep(0.02)
        os.kill(rig.proc.pid, signal.SIGCONT)
        time.sleep(0.08)                                       # then the host hiccups: 80 ms wall
        rig.heartbeat()
    for _ in range(10):
        rig.heartbeat()
        time.sleep(0.02)
    tm = rig.next_telemetry()
    assert tm.fault == 0 and tm.enabled, tm.fault_names
    rig.disable()


def test_link_cut_stops_motors(rig):
    arm(rig, zero=False)
    rig.send_setpoint(10.0, 0.0, duration_s=2.0, wait=True)
    time.sleep(0.2)
    rig.heartbeat()
    t_cut = rig.link(False)
    s = _wait_for(lambda: (lambda s: s if s["v_psi"] == 0 else None)(rig.truth()), 1.0)
    assert s is not None and s["t"] - t_cut <= 0.25


# ------------------------------------------------------------------ (d) bad frames
def test_corrupted_truncated_random_frames_rejected_counted_no_motion(rig):
    import json
    from pathlib import Path
    vec = json.loads((Path(__file__).resolve().parents[2] / "hil" / "test_vectors.json").read_text())
    rng = random.Random(7)
    move = P.setpoint(99, 1000, 1000, 500)                       # +10 deg: must never happen
    chunks = [bytes.fromhex(v["wire"]) for v in vec["invalid"]]
    for _ in range(40):
        w = bytearray(move)
        kind = rng.randrange(3)
        if kind == 0:                                            # truncated
            w = w[:rng.randrange(1, len(w) - 1)] + b"\x00"
        elif kind == 1:                                          # bit flip
            i = rng.randrange(len(w) - 1)
            w[i] ^= 1 << rng.randrange(8)
            w[i] = w[i] or 0x11
        else:                                                    # random bytes
            w = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(2, 70))) + b"\x00"
        chunks.append(bytes(w))
    stream = b"".join(chunks)
    expect = P.StreamDecoder(P.H2D_BODY_LEN)
    res = expect.feed(stream)
    assert res and all(isinstance(x, P.Rejected) for x in res)

    arm(rig)
    before = rig.status()
    # whole frames only, with valid heartbeats in between (they must survive the garbage); paced on
    # the board's own time, so an emulator the OS stalls, even for long, does not get the garbage in
    # one burst faster than the firmware reads it (H59)
    for i, c in enumerate(chunks):
        rig.send_raw(c)
        if i % 4 == 3:
            rig.heartbeat()
            rig.clock.board_sleep(0.01)
    for _ in range(5):
        rig.heartbeat()
        rig.clock.board_sleep(0.03)
    after = rig.status()
    for k in ("bad_cobs", "truncated", "bad_crc", "unknown_type", "bad_length", "oversize"):
        assert getattr(after, k) - getattr(before, k) == expect.counters[k], k
    total = sum(expect.counters[k] for k in P.REASONS)
    assert total == len(res) and total >= 50
    tm = rig.next_telemetry()
    assert tm.enabled and not tm.fault
    assert tm.psi_cmd_deg == 0 and tm.theta_cmd_deg == 0
    s = rig.truth()
    assert abs(s["psi"]) < 0.2 and abs(s["theta"]) < 0.2, s
    # the device-to-host type in the vectors has a valid CRC but not this session's token: counted
    # by the session checks, not answered (protocol 2; protocol 1 answered it with a NACK)
    assert after.nacks == before.nacks
    assert after.bad_token > before.bad_token


# ------------------------------------------------------------------ (e) limits
def test_setpoints_beyond_limits_or_too_fast_are_refused(rig):
    arm(rig)
    with Heartbeat(rig):
        with pytest.raises(RigRefused) as ei:
            rig.send_setpoint(45.0, 0.0, duration_s=5.0, wait=True)
        assert ei.value.reason == "limit"
        with pytest.raises(RigRefused) as ei:
            rig.send_setpoint(0.0, -40.5, duration_s=5.0, wait=True)
        assert ei.value.reason == "limit"
        with pytest.raises(RigRefused) as ei:                 # 0.5 deg in 10 ms = 50 deg/s
            rig.send_setpoint(0.5, 0.0, duration_s=0.01, wait=True)
        assert ei.value.reason == "velocity"
        with pytest.raises(RigRefused) as ei:                 # 30 deg in 0.5 s = 60 deg/s
            rig.send_setpoint(30.0, 0.0, duration_s=0.5, wait=True)
        assert ei.value.reason == "velocity"
        # a refusal of a streamed (non-waiting) setpoint surfaces on the next call
        rig.send_setpoint(80.0, 0.0)
        time.sleep(0.05)
        with pytest.raises(RigRefused):
            rig.send_setpoint(0.0, 0.0)
        time.sleep(0.3)
        s = rig.truth()
        assert abs(s["psi"]) < 0.2 and abs(s["theta"]) < 0.2, s    # nothing was followed
        tm = rig.next_telemetry()
        assert tm.psi_cmd_deg == 0 and tm.theta_cmd_deg == 0
        st = rig.status()
        assert st.setpoints_refused >= 5
        # legal ones still work: 0.4 deg in 10 ms = 40 deg/s, then a slow move to 3 deg
        rig.send_setpoint(0.4, 0.0, duration_s=0.01, wait=True)
        rig.send_setpoint(3.0, -2.0, duration_s=0.5, wait=True)
        time.sleep(0.9)
    tm = rig.next_telemetry()
    assert abs(tm.psi_deg - 3.0) <= 0.3 and abs(tm.theta_deg + 2.0) <= 0.3, tm


# ------------------------------------------------------------------ (f) stop button
def test_stop_button_cuts_motors_within_50ms(rig):
    arm(rig)
    rig.send_setpoint(15.0, 10.0, duration_s=1.5, wait=True)
    with Heartbeat(rig):
        time.sleep(0.4)
        # both motors driven (the voltage on each ripples under the position loop: 0.7-2.8 V on θ here)
        moving = _wait_for(lambda: (lambda s: s if abs(s["v_psi"]) > 1.0 and abs(s["v_theta"]) > 1.0 else None)(
            rig.truth()), timeout=0.3, period=0.005)
        assert moving is not None, rig.truth()
        t_open = rig.set_button(True)
        s = _wait_for(lambda: (lambda s: s if s["v_psi"] == 0 and s["v_theta"] == 0 else None)(
            rig.truth()), timeout=1.0, period=0.001)
        assert s is not None, "motors still powered with the stop button open"
        assert s["t"] - t_open <= 0.05, s["t"] - t_open
        tm = _wait_for(lambda: (lambda t: t if t.fault else None)(rig.next_telemetry()), 1.0)
        assert tm is not None and "stop_button" in tm.fault_names and not tm.enabled
        with pytest.raises(RigRefused) as ei:                 # cannot clear while open
            with rig.homing():
                rig.clear_fault()
        assert ei.value.reason == "button_open"
        with pytest.raises(RigRefused):
            rig.enable()
        time.sleep(0.2)
        s = rig.truth()
        assert s["v_psi"] == 0 and s["w_psi"] == 0
        rig.set_button(False)
        clear_and_enable(rig)
        assert rig.next_telemetry().enabled


def test_estop_command(rig):
    arm(rig, zero=False)
    rig.send_setpoint(10.0, 0.0, duration_s=1.0, wait=True)
    with Heartbeat(rig):
        time.sleep(0.3)
        rig.estop()
        s = _wait_for(lambda: (lambda s: s if s["v_psi"] == 0 else None)(rig.truth()), 1.0)
        assert s is not None
        tm = _wait_for(lambda: (lambda t: t if t.fault else None)(rig.next_telemetry()), 1.0)
        assert tm is not None and "estop" in tm.fault_names and not tm.enabled
        with pytest.raises(RigRefused):
            rig.send_setpoint(tm.psi_deg, 0.0, wait=True)


@pytest.mark.trips
def test_a_jam_is_backed_off_to_overload_and_an_under_reading_sense_leaves_it_to_the_stall_check(rig):
    """The real firmware, a jammed psi gimbal: its motor draws the stall current, the current limit
    holds, the firmware backs off (telemetry flag, setpoints refused) and latches overload_psi;
    with a sense reading a third of the current the limit is never reached and the stall check
    (400 ms without a count at full drive) cuts it."""
    arm(rig, zero=False)
    rig.block("psi", True)
    rig.send_setpoint(5.0, 0.0, duration_s=0.2, wait=True)
    seen = []
    with Heartbeat(rig):
        tm = _wait_for(lambda: (lambda t: seen.append(t) or (t if t.fault else None))(rig.next_telemetry()), 5.0)
    assert tm is not None and tm.fault_names == ("overload_psi",), tm
    assert any(t.backoff for t in seen) and max(t.current_a[0] for t in seen) > 0.8
    assert rig.truth()["v_psi"] == 0
    with rig.homing():
        rig.clear_fault()
    rig.handshake()                                         # a new session: new bounds and limits
    arm(rig, zero=False)
    rig.sense("psi", gain=0.3)
    rig.send_setpoint(5.0, 0.0, duration_s=0.2, wait=True)
    with Heartbeat(rig):
        tm = _wait_for(lambda: (lambda t: t if t.fault else None)(rig.next_telemetry()), 3.0)
    assert tm is not None and tm.fault_names == ("stall_psi",), tm


@pytest.mark.trips
def test_a_broken_or_shorted_current_sense_is_a_fault_and_refuses_enable(rig):
    """Bad input of the sense (the real firmware): a broken wire while the motor drives latches
    sense_theta; a short (full scale) at rest makes ENABLE refuse (NACK sense), and while enabled
    latches sense_psi within milliseconds."""
    arm(rig, zero=False)
    rig.sense("theta", "open")
    with Heartbeat(rig):
        rig.send_setpoint(0.0, 8.0, duration_s=0.4, wait=True)
        tm = _wait_for(lambda: (lambda t: t if t.fault else None)(rig.next_telemetry()), 2.0)
    assert tm is not None and tm.fault_names == ("sense_theta",), tm
    rig.sense("theta", "ok")
    rig.sense("psi", "short")
    with rig.homing():
        rig.clear_fault()
    with pytest.raises(RigRefused, match="sense"):
        rig.enable()
    rig.sense("psi", "ok")
    time.sleep(0.1)
    rig.enable()                                            # calibrated once the reading is back at rest
    t_short = rig.sense("psi", "short")
    with Heartbeat(rig):
        tm = _wait_for(lambda: (lambda t: t if t.fault else None)(rig.next_telemetry()), 1.0)
    assert tm is not None and "sense_psi" in tm.fault_names and tm.t_s - t_short < 0.05, (tm, t_short)


def test_a_slow_disk_does_not_stop_an_acquisition(rig, tmp_path, monkeypatch):
    """The session file is fsynced after every sample, and an fsync can take hundreds of ms on a busy
    disk. Waiting for it in the control loop sends no frame meanwhile: past the 200 ms watchdog the
    firmware cut the motors mid-acquisition (CI, session 8). The fsync now runs beside the loop."""
    import os as _os

    import hil.acquire as acq

    real = _os.fsync
    slow = []

    def slow_fsync(fd):
        slow.append(fd)
        time.sleep(0.35)                               # a disk busy with someone else's writes
        real(fd)

    monkeypatch.setattr(_os, "fsync", slow_fsync)
    out = tmp_path / "s.csv"
    s = acq.acquire(rig, np.array([[5.0, 0.0], [5.0, 5.0], [-5.0, 5.0]]), out, echo=None)
    assert s.n == 3 and len(slow) >= 3                  # every sample was synced, none stopped the rig
    assert out.read_text().count("\n") >= 3 + 1 and "stopped" not in out.read_text()
