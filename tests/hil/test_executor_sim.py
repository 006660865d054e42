"""ankle-ocp run on the in-process twin (SimRig on simulated time): completion within tracking
bounds, soft stop on Ctrl-C / faults / tracking error / lost link, firmware semantics of SimRig,
and bad input. Fast: the twin runs ~15x faster than real time."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ankle_ocp.model import PatientModel
from hil.executor import RunAborted, run_plan
from ankle_ocp.faults import FAULT_ESTOP, FAULT_STALL_PSI, FAULT_STOP_BUTTON, FAULT_WATCHDOG
from hil.base import RigError, RigRefused
from ankle_ocp.formats.runlog import REQUIRED_COLUMNS, platform_quaternions, read_run_log, swing_twist
from hil.sim_rig import SimRig
from tests.conftest import run_cli
from ankle_ocp.limits import RigLimits
from ankle_ocp.formats.plan import read_plan, summary_path, write_plan, write_summary

AXES = (10.0, 79.0, 42.0, 22.0)


def test_platform_quaternion_matches_kinematics():
    from ankle_ocp import kinematics as kin

    q = platform_quaternions(np.array([12.0]), np.array([-7.0]), np.array([5.0]))[0]
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(R, kin.platform_rotation(*np.radians([12.0, -7.0, 5.0])), atol=1e-12)
    # a pure rotation about T has no swing; a rotation about a perpendicular axis is all swing
    T = PatientModel(*AXES).ttj_axis_rig()
    qt = np.array([[math.cos(0.1), *(math.sin(0.1) * T)]])
    tw, sw = swing_twist(qt, T)
    assert tw[0] == pytest.approx(math.degrees(0.2)) and sw[0] == pytest.approx(0.0, abs=1e-6)
    perp = np.cross(T, [1.0, 0, 0])
    perp /= np.linalg.norm(perp)
    tw, sw = swing_twist(np.array([[math.cos(0.05), *(math.sin(0.05) * perp)]]), T)
    assert tw[0] == pytest.approx(0.0, abs=1e-9) and sw[0] == pytest.approx(math.degrees(0.1))


def test_plan_runs_to_the_end_within_tracking_bounds(plan_files, tmp_path):
    plan_path, model_path = plan_files
    limits = RigLimits()
    plan = read_plan(plan_path, limits)
    rig = SimRig(sim_axes=AXES, realtime=False)
    log = tmp_path / "log.csv"
    rep = run_plan(rig, plan, limits, log, model=PatientModel.load(model_path), echo=None)
    assert rep.completed and rep.stop_reason is None and rep.n_streamed == len(plan)
    assert rep.rms_tracking_deg <= 0.3 and rep.peak_tracking_deg <= 1.0
    assert rep.max_schedule_lag_s < 1e-9                         # simulated clock: exact schedule
    # the encoders saw motion about the intended axes only (quantisation + servo error)
    assert set(rep.off_axis) == {"dfpf", "inev"}
    for kind, d in rep.off_axis.items():
        assert d["rms_off_axis_deg"] < 0.3 and d["peak_off_axis_deg"] < 1.0, kind
        assert rep.plan_off_axis[kind]["peak_off_axis_deg"] < 1e-3
    assert rep.off_axis["dfpf"]["about_axis_range_deg"][1] - rep.off_axis["dfpf"]["about_axis_range_deg"][0] > 15
    # the log: required columns, one row per period, plan time on an exact grid
    lg = read_run_log(log)
    for c in REQUIRED_COLUMNS:
        assert c in lg.columns
    plan_rows = np.array([p == "plan" for p in lg["phase"]])
    assert plan_rows.sum() == len(plan)
    assert np.allclose(np.diff(lg["t_s"][plan_rows]), plan.dt, atol=1e-9)
    assert np.allclose(lg["psi_cmd_deg"][plan_rows], plan.psi_deg, atol=1e-4)
    assert np.nanmax(lg["tracking_err_deg"]) == pytest.approx(rep.peak_tracking_deg, abs=1e-4)
    assert any("run completed" in c for c in lg.comments)
    # ends at neutral, motors off
    tr = rig.truth()
    assert abs(tr["psi"]) < 0.3 and abs(tr["theta"]) < 0.3 and not rig.enabled


def test_wrong_model_shows_off_axis_motion(plan_files, tmp_path):
    """The plan is made for the paper's axes; a patient with other axes moves off them."""
    plan_path, model_path = plan_files
    limits = RigLimits()
    plan = read_plan(plan_path, limits)
    rig = SimRig(sim_axes=(20.0, 70.0, 30.0, 10.0), realtime=False)
    rep = run_plan(rig, plan, limits, tmp_path / "log.csv", model=PatientModel.load(model_path), echo=None)
    assert rep.completed
    assert rep.off_axis["dfpf"]["peak_off_axis_deg"] > 1.0       # vs < 0.4 deg for the right patient


def test_cli_run_completes_and_guards_the_log(plan_files, tmp_path, capsys, fast_rig):
    plan_path, _ = plan_files
    log = tmp_path / "log.csv"
    rc, out, err = run_cli(["run", plan_path, "--rig", "sim", "--log", log], capsys)
    assert rc == 0, err
    assert "run completed" in out and "off-axis dfpf" in out      # model found via the summary
    assert "joint-space envelope: model" in out and "closest to the envelope (measured)" in out
    assert "# envelope: model" in log.read_text()
    size = log.stat().st_size
    rc, out, err = run_cli(["run", plan_path, "--rig", "sim", "--log", log], capsys)
    assert rc == 2 and "--force" in err and len(err.strip().splitlines()) == 1
    assert log.stat().st_size == size                            # recorded data untouched
    rc, _, err = run_cli(["run", plan_path, "--rig", "sim", "--log", log, "--force"], capsys)
    assert rc == 0, err


def _stop_rows(log):
    lg = read_run_log(log)
    phase = np.array(lg["phase"])
    return lg, phase


def test_ctrl_c_soft_stops_parks_keeps_the_log_and_exits_130(plan_files, tmp_path, capsys, fast_rig):
    plan_path, _ = plan_files
    made, events = fast_rig
    events.append((2.0, lambda r: r.interrupt()))               # Ctrl-C two seconds in
    log = tmp_path / "log.csv"
    rc, out, err = run_cli(["run", plan_path, "--rig", "sim", "--log", log], capsys)
    assert rc == 130 and "interrupted" in err
    lg, phase = _stop_rows(log)
    assert (phase == "plan").sum() > 100 and (phase == "stop").sum() > 5
    assert any("interrupted" in c for c in lg.comments)
    # the stop is jerk-limited from the commanded state: bounded acceleration, ends at rest
    stop = phase == "stop"
    last_plan = np.nonzero(phase == "plan")[0][-1]
    cmd = np.column_stack([lg["psi_cmd_deg"], lg["theta_cmd_deg"]])[last_plan - 2:][: stop.sum() + 3]
    acc = np.diff(cmd, 2, axis=0) / 0.01 ** 2
    assert np.abs(acc).max() <= 60 * 1.1
    assert np.abs(np.diff(cmd[-3:], axis=0)).max() < 1e-3
    # then slowly back to neutral, logged as park rows after the stop rows (Ctrl-C included)
    park = phase == "park"
    assert park.sum() > 20 and np.nonzero(park)[0][0] > np.nonzero(stop)[0][-1]
    pcmd = np.column_stack([lg["psi_cmd_deg"], lg["theta_cmd_deg"]])[park]
    assert np.abs(np.diff(pcmd, axis=0)).max() / 0.01 <= 10.0 + 1e-6 and np.abs(pcmd[-1]).max() < 1e-6
    assert any("after the stop: soft stop, then back to neutral" in c for c in lg.comments)
    rig = made[0]
    assert not rig.enabled                                      # motors off
    assert abs(rig.truth()["w_psi"]) < 1e-6 and abs(rig.truth()["w_theta"]) < 1e-6
    assert abs(rig.truth()["psi"]) < 0.3 and abs(rig.truth()["theta"]) < 0.3


def test_fault_mid_run_soft_stops_exit_3_with_log(plan_files, tmp_path, capsys, fast_rig):
    plan_path, _ = plan_files
    made, events = fast_rig
    events.append((2.5, lambda r: r.set_button(True)))          # patient presses the stop button
    log = tmp_path / "log.csv"
    rc, out, err = run_cli(["run", plan_path, "--rig", "sim", "--log", log], capsys)
    assert rc == 3
    assert "stop_button" in err and "soft stop done" in err and len(err.strip().splitlines()) == 1
    lg, phase = _stop_rows(log)
    n_plan = (phase == "plan").sum()
    assert 150 < n_plan < 300
    assert int(lg["fault"][-1]) & FAULT_STOP_BUTTON
    assert lg["fault"][phase == "plan"][:100].max() == 0
    assert "stopped: rig fault latched" in out


@pytest.mark.trips
@pytest.mark.parametrize("hook, words", [
    (lambda r: r.block("psi"), ("backed off the psi gimbal",)),
    (lambda r: r.link(False), ("link lost",)),
])
def test_watched_conditions_stop_the_run(plan_files, tmp_path, hook, words):
    plan_path, _ = plan_files
    limits = RigLimits()
    plan = read_plan(plan_path, limits)
    rig = SimRig(sim_axes=AXES, realtime=False)
    rig.at(1.5, hook)
    with pytest.raises(RunAborted) as ei:
        run_plan(rig, plan, limits, tmp_path / "log.csv", echo=None)
    assert any(w in str(ei.value) for w in words), str(ei.value)
    assert ei.value.exit_code == 3 and not ei.value.report.completed
    assert ei.value.report.n_streamed < len(plan)


def _short_plan():
    """A 1.8 s hand-made plan: to (6, -4) deg and back."""
    from ankle_ocp.formats.plan import Plan
    from ankle_ocp.moves import GimbalState, move_to

    limits = RigLimits()
    a = move_to(GimbalState.at_rest([0, 0]), GimbalState.at_rest([6, -4]), limits).pos
    b = move_to(GimbalState.at_rest([6, -4]), GimbalState.at_rest([0, 0]), limits).pos
    g = np.vstack([[[0, 0]] * 3, a, b[1:], [[0, 0]] * 3])
    n = len(g)
    return Plan(np.arange(n) * 0.01, np.column_stack([g, np.zeros(n)]), np.zeros((n, 2)), ["rest"] * n, 0.01), limits


def test_realtime_sim_runs_on_the_wall_clock(tmp_path):
    """A 1.8 s hand-made plan on the real-time twin (background thread)."""
    import time

    plan, limits = _short_plan()
    rig = SimRig(sim_axes=AXES, realtime=True)
    t0 = time.monotonic()
    rep = run_plan(rig, plan, limits, tmp_path / "log.csv", echo=None)
    wall = time.monotonic() - t0
    assert rep.completed and rep.rms_tracking_deg < 0.3 and rep.peak_tracking_deg < 1.0
    assert wall >= plan.duration                    # paced by the wall clock, not free-running
    # The schedule lag is reported, and stays far below the plan's length; its typical size on a
    # quiet machine (a few ms) is a benchmark figure (benchmarks/hil.py), not a timed test, since a
    # loaded 2-core CI machine stalls the thread for 100 ms at times.
    assert 0.0 <= rep.max_schedule_lag_s < 0.5


class _HeldReader(SimRig):
    """A real-time twin whose host reads one sample 0.4 s late once, at its 60th reading (its
    reader held by the OS while the rig's newer samples wait unread)."""

    reads = 0

    def telemetry(self, timeout_s: float = 1.0):
        import dataclasses

        tm = super().telemetry(timeout_s)
        self.reads += 1
        return dataclasses.replace(tm, host_time_s=tm.host_time_s - 0.4) if self.reads == 60 else tm


def test_a_host_that_read_one_sample_late_reads_again_before_it_calls_the_link_lost(tmp_path):
    plan, limits = _short_plan()
    rig = _HeldReader(sim_axes=AXES, realtime=True)
    rep = run_plan(rig, plan, limits, tmp_path / "log.csv", echo=None)
    assert rig.reads > 60 and rep.completed


def test_a_realtime_link_that_is_lost_still_stops_the_run(tmp_path):
    plan, limits = _short_plan()
    rig = SimRig(sim_axes=AXES, realtime=True)

    def cut(k, tm):
        if k == 40:
            rig.link(False)

    with pytest.raises(RunAborted) as ei:
        run_plan(rig, plan, limits, tmp_path / "log.csv", echo=None, on_sample=cut)
    assert "link lost" in str(ei.value) or "watchdog" in str(ei.value), str(ei.value)


def test_the_front_ends_first_report_comes_while_the_motors_are_off(tmp_path):
    """A display that takes 300 ms to start (rich's import and thread on a loaded machine) on its
    first progress report: made before ENABLE, so not in the first tick of the motion, past the
    firmware's 200 ms watchdog (H60: the CI stopped a run on the twin after 2 samples so)."""
    import time

    plan, limits = _short_plan()
    rig = SimRig(sim_axes=AXES, realtime=True)
    calls = []

    def progress(done, total):
        if not calls:
            calls.append(rig.telemetry().enabled if rig.info is not None else False)
            time.sleep(0.3)
        calls.append(done)

    rep = run_plan(rig, plan, limits, tmp_path / "log.csv", echo=None, progress=progress)
    assert rep.completed and calls[0] is False and calls[1] == 0.0


def test_a_stalled_realtime_twin_does_not_trip_its_watchdog_on_time_it_made_up():
    """The real-time twin held for 400 ms (the OS, a long C call: its host is held as long) goes on
    without running its 200 ms watchdog over time in which no host could send (H60)."""
    import time

    rig = SimRig(sim_axes=AXES, realtime=True)
    rig.connect()
    try:
        _arm(rig)
        for _ in range(5):
            rig.heartbeat()
            time.sleep(0.02)
        t_sim = rig.sim_time
        with rig._lock:                              # the twin's thread cannot step meanwhile
            time.sleep(0.4)
        rig.heartbeat()
        for _ in range(10):
            time.sleep(0.02)
            rig.heartbeat()
        tm = rig.telemetry()
        assert not tm.fault & FAULT_WATCHDOG and tm.enabled, tm.fault_names
        assert rig.sim_time - t_sim < 0.4            # the time it lost was dropped, not raced through
    finally:
        rig.close()


# ---- SimRig firmware semantics -----------------------------------------------------------------
def _arm(rig):
    """Protocol 2: ZERO in the homing state, session bounds (the compiled +-40 deg), ENABLE."""
    with rig.homing():
        rig.zero()
    rig.set_bounds((-40, 40), (-40, 40))
    rig.enable()


def _rig():
    rig = SimRig(realtime=False)
    rig.connect()
    _arm(rig)
    return rig


def test_setpoint_refusals_raise_on_the_next_call_or_at_once():
    rig = _rig()
    rig.send_setpoint(41.0, 0.0, 0.5)                        # outside +-40 deg: refused (NACK)
    with pytest.raises(RigRefused) as ei:
        rig.send_setpoint(0.0, 0.0)
    assert ei.value.reason == "limit"
    with pytest.raises(RigRefused) as ei:
        rig.send_setpoint(1.0, 0.0, 0.01, wait=True)         # 100 deg/s > 45 deg/s
    assert ei.value.reason == "velocity"
    rig.send_setpoint(0.4, 0.0, 0.01, wait=True)             # 40 deg/s is fine
    rig.advance(0.5)
    assert rig.telemetry().psi_deg == pytest.approx(0.5, abs=0.25)


def test_watchdog_estop_button_zero_and_clear_fault():
    rig = _rig()
    with pytest.raises(RigRefused):
        rig.zero()                                           # busy while enabled
    rig.advance(0.25)                                        # no frame for 250 ms
    assert rig.telemetry().fault & FAULT_WATCHDOG and not rig.telemetry().enabled
    with pytest.raises(RigRefused):
        rig.enable()                                         # latched
    with rig.homing():
        rig.clear_fault()
    rig.enable()
    rig.estop()
    rig.advance(0.02)
    assert rig.telemetry().fault & FAULT_ESTOP
    rig.set_button(True)
    rig.advance(0.01)
    with pytest.raises(RigRefused), rig.homing():
        rig.clear_fault()                                    # refused while the cause persists
    rig.set_button(False)
    with rig.homing():
        rig.clear_fault()
    rig.enable()
    rig.link(False)
    with pytest.raises(RigError):
        rig.heartbeat() or rig.disable()


@pytest.mark.trips
def test_a_jammed_gimbal_is_backed_off_then_overload_and_with_an_under_reading_sense_the_stall_check_stops_it():
    """A jam draws the stall current: the current limit holds, the firmware backs off and latches
    overload_psi (before the stall check's 400 ms). A sense reading a third of the current never
    reaches the limit, but a gimbal without a count drawing above 6/8 of it is held back too (safety
    H51): backed off (against the jam the back-off cannot move either, and the stall check may end it).
    One reading a fifth reaches neither: the stall check behind them still cuts the motor."""
    for gain, ends in ((1.0, {("overload_psi",)}), (0.3, {("overload_psi",), ("stall_psi",)})):
        rig = _rig()
        rig.block("psi")
        rig.sense("psi", gain=gain)
        with pytest.raises(RigRefused, match="backoff|fault"):
            for k in range(100):
                rig.send_setpoint(min(10.0, 0.3 * k), 0.0)
                rig.advance(0.01)
        rig.advance(3.5)                                   # the back-off, at most 3 s
        assert rig.telemetry().fault_names in ends and rig.firmware.overloads == 1, gain
    rig = _rig()
    rig.block("psi")
    rig.sense("psi", gain=0.2)
    with pytest.raises(RigRefused, match="fault"):
        for k in range(150):
            rig.send_setpoint(min(10.0, 0.3 * k), 0.0)
            rig.advance(0.01)
    assert rig.telemetry().fault & FAULT_STALL_PSI and rig.firmware.overloads == 0


def test_motor_dynamics_and_encoder_quantisation():
    rig = _rig()
    for k in range(1, 201):                                  # 20 deg/s ramp to 20 deg
        rig.send_setpoint(0.1 * k, -0.05 * k)
        rig.advance(0.01)
    rig.advance(0.5)
    tm = rig.telemetry()
    assert tm.psi_deg == pytest.approx(20.0, abs=0.25) and tm.theta_deg == pytest.approx(-10.0, abs=0.25)
    assert (tm.psi_deg / 0.25).is_integer() and (tm.phi_deg / (360 / 4096)) == pytest.approx(round(tm.phi_deg / (360 / 4096)))
    tr = rig.truth()
    from ankle_ocp.chain import ChainModel, solve_path
    m = PatientModel(*AXES)
    phi = solve_path(ChainModel.from_patient(m, with_positions=False), [tr["psi"]], [tr["theta"]])[0].phi_deg
    assert tm.phi_deg == pytest.approx(phi, abs=360 / 4096)


def test_backlash_shows_as_lost_motion():
    rig = SimRig(realtime=False, backlash_deg=1.0)
    rig.connect()
    _arm(rig)
    rig.send_setpoint(0.3, 0.0, 0.1)
    rig.advance(1.0)
    assert rig.telemetry().psi_deg == pytest.approx(0.25, abs=0.26)   # the gimbal follows its encoder
    tr = rig.truth()
    assert abs(tr["motor_psi"] - tr["psi"]) <= 0.5 + 1e-7


# ---- bad input: exit 2, nothing moved ------------------------------------------------------------
def test_bad_inputs_exit_2(plan_files, tmp_path, capsys):
    plan_path, _ = plan_files
    log = tmp_path / "log.csv"
    bad = tmp_path / "bad.csv"
    lines = plan_path.read_text().splitlines()
    cells = lines[2].split(",")
    cells[1] = "x"                                           # a non-number in psi_deg, row 3
    bad.write_text("\n".join([lines[0], lines[1], ",".join(cells)] + lines[3:]) + "\n")
    cases = [
        (["run", tmp_path / "missing.csv", "--rig", "sim", "--log", log], "missing.csv"),
        (["run", bad, "--rig", "sim", "--log", log], "bad.csv"),
        (["run", plan_path, "--rig", "sim", "--sim-axes", "10,79,42", "--log", log], "--sim-axes"),
        (["run", plan_path, "--rig", "sim", "--sim-axes", "10,abc,42,22", "--log", log], "--sim-axes"),
        (["run", plan_path, "--rig", "/dev/ttyACM9", "--sim-axes", "10,79,42,22", "--log", log], "--sim-axes"),
        (["run", plan_path, "--rig", "sim", "--log", log, "--rig-config", tmp_path / "nope.toml"], "nope.toml"),
        (["run", plan_path, "--rig", "sim", "--log", log, "--model", tmp_path / "nope.json"], "nope.json"),
    ]
    for args, word in cases:
        rc, out, err = run_cli(args, capsys)
        assert rc == 2, (args, err)
        assert word in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not log.exists()
    log.write_text("precious\n")
    rc, _, err = run_cli(["run", plan_path, "--rig", "sim", "--log", log], capsys)
    assert rc == 2 and "--force" in err and log.read_text() == "precious\n"


def test_plan_outside_the_rig_limits_is_bad_input(plan_files, tmp_path, capsys):
    plan_path, _ = plan_files
    rig_toml = tmp_path / "rig.toml"
    rig_toml.write_text("[gimbal]\nrange_deg = [[-3, 3], [-3, 3]]\n")
    rc, _, err = run_cli(["run", plan_path, "--rig", "sim", "--log", tmp_path / "l.csv", "--rig-config", rig_toml], capsys)
    assert rc == 2 and "outside the rig range" in err


def test_real_sigint_on_the_realtime_twin_exit_130(plan_files, tmp_path):
    """A real Ctrl-C (SIGINT) to ``ankle-ocp run --rig sim`` (wall clock): soft stop, log kept, 130."""
    import signal
    import subprocess
    import sys
    import time

    plan_path, _ = plan_files
    log = tmp_path / "log.csv"
    p = subprocess.Popen([sys.executable, "-m", "ankle_ocp", "run", str(plan_path), "--rig", "sim", "--home", "--confirm",
                          "--log", str(log)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not log.exists() or log.read_text().count(",plan,") < 100):
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 130, err
    assert "interrupted (motors stopped)" in err and "Traceback" not in err
    lg = read_run_log(log)
    phase = np.array(lg["phase"])
    assert (phase == "plan").sum() >= 100 and (phase == "stop").sum() > 5
    assert np.abs(np.diff(lg["psi_cmd_deg"][phase == "stop"][-3:])).max() < 1e-3   # came to rest


@pytest.mark.parametrize("stale", [3, 30, 80])
def test_the_start_waits_for_telemetry_that_shows_the_motors_on(stale):
    """The ENABLE's ACK can overtake the telemetry (seen under simavr at the board's start: the first
    frame after it still said disabled, and the run stopped with 'the motors were disabled by the
    rig'): the start waits for a frame showing them on, up to ENABLE_WAIT_S, and stops only then."""
    import types

    from hil.stream import ENABLE_WAIT_S, rig_clock, start_motion

    rig = SimRig(realtime=False)
    rig.connect()
    real = rig.telemetry
    calls = {"n": None}

    def lagging(self, timeout_s=1.0):
        tm = real(timeout_s)
        if calls["n"] is not None and calls["n"] < stale:       # the frames from before the ENABLE
            calls["n"] += 1
            from dataclasses import replace
            return replace(tm, enabled=False)
        return tm

    enable = rig.enable

    def enable_then_lag(self):
        enable()
        calls["n"], calls["t"] = 0, clock.now()

    rig.telemetry = types.MethodType(lagging, rig)
    rig.enable = types.MethodType(enable_then_lag, rig)
    clock = rig_clock(rig)
    with rig:
        tm = start_motion(rig, clock, 0.01, True, np.zeros((5, 2)))
        waited = clock.now() - calls["t"]
    if stale * 0.01 < ENABLE_WAIT_S:
        assert tm.enabled and waited < stale * 0.01 + 0.05
    else:
        assert not tm.enabled and ENABLE_WAIT_S <= waited < ENABLE_WAIT_S + 0.05
