"""The host schedules on the emulated board's time (hil.emulator_rig.EmulatorClock): simavr runs
slower than real time on a slow or loaded machine, and a host on the wall clock would then stream
a plan faster than planned in the firmware's time (docs/notes/emulator-clock.md)."""
from __future__ import annotations

import struct
import time

import pytest

from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from hil.emulator_rig import EmulatorClock, EmulatorRig
from hil.executor import run_plan
from tests.helpers import arm


class _Board:
    """A file written like ankle_emu's --clock-file."""

    def __init__(self, path):
        self.path = path
        self.set(0.0)

    def set(self, t: float) -> None:
        with open(self.path, "r+b" if self.path.exists() else "wb") as f:
            f.write(struct.pack("d", t))


def _short_plan():
    """One small DF/PF repetition for the model the emulator's foot has (4.73 s)."""
    from trajectories.planner import plan_protocol
    from trajectories.protocol import Protocol

    proto = Protocol.from_dict({"rest_s": 0.3, "rom_deg": {"df": 20, "pf": 50, "inv": 35, "ev": 15},
                                "exercise": [{"kind": "dfpf", "df_deg": 8, "pf_deg": 10, "reps": 1,
                                              "max_speed_dps": 30}]})
    return plan_protocol(PatientModel(10.0, 79.0, 42.0, 22.0), proto, RigLimits())


def _timed_run(rig, plan):
    """Run ``plan`` on ``rig`` (connected here): the report, the firmware's time from the first sample
    to the last, and the wall time."""
    fw_t: list[float] = []
    rig.connect()
    w0 = time.monotonic()
    report = run_plan(rig, plan, RigLimits(), None, echo=None, zero=True,
                      on_sample=lambda k, tm: fw_t.append(tm.t_s))
    return report, fw_t[-1] - fw_t[0], time.monotonic() - w0


def test_the_clock_follows_the_board_and_goes_on_at_wall_rate_when_the_board_stops(tmp_path):
    board = _Board(tmp_path / "clock")
    clock = EmulatorClock()
    clock.attach(str(board.path))
    t0 = clock.now()
    board.set(0.5)                                  # the board ran 0.5 s, however long that took
    assert clock.now() - t0 == pytest.approx(0.5)
    board.set(0.6)
    assert clock.now() - t0 == pytest.approx(0.6)
    time.sleep(0.1)                                 # stopped, but for less than STALL_S: the host waits
    assert clock.now() - t0 == pytest.approx(0.6)
    time.sleep(EmulatorClock.STALL_S + 0.2)         # stopped for longer: wall rate after STALL_S
    waited = clock.now() - t0 - 0.6
    assert 0.15 <= waited <= 0.35, waited
    before = clock.now()
    board.set(0.7)                                  # it resumes: the time never goes back
    assert clock.now() == pytest.approx(before + 0.1)
    clock.detach()                                  # gone: wall rate after STALL_S
    t1 = clock.now()
    time.sleep(EmulatorClock.STALL_S + 0.1)
    assert clock.now() > t1


def test_a_plan_streams_at_the_firmwares_time_on_an_emulator_slower_than_real_time(emulator_built):
    """The emulator held at half real time (--speed 0.5): the plan's 100 Hz setpoints follow the board,
    so none is refused as too fast, the run lasts the plan's duration in the firmware's time and
    tracks as on a real-time emulator. On the wall clock the plan ran at twice its speed there."""
    plan = _short_plan()
    rig = EmulatorRig(sim_axes=(10.0, 79.0, 42.0, 22.0), speed=0.5)
    report, span, wall = _timed_run(rig, plan)
    print(f"\n[emulator clock] a {plan.duration:.2f} s plan on an emulator at 0.5x: {span:.2f} s of firmware "
          f"time between its first and last sample, {wall:.1f} s wall; tracking RMS {report.rms_tracking_deg:.3f} deg")
    assert report.completed and not report.fault
    assert span == pytest.approx(plan.duration, rel=0.03, abs=0.05)
    assert wall > 1.6 * plan.duration                # it really ran at about half real time
    assert report.rms_tracking_deg < 0.5


def test_move_to_follows_the_board_on_a_slow_emulator(emulator_built):
    """Rig.move_to at 30 deg/s on an emulator at half real time: on the wall clock that is 60 deg/s in
    the firmware's time, past its 45 deg/s limit, and the gimbals never got there."""
    with EmulatorRig(speed=0.5) as rig:
        arm(rig)
        tm = rig.move_to(10.0, -10.0, speed_dps=30.0)
        assert not tm.fault and rig.status().setpoints_refused == 0


def test_a_plain_serial_rig_on_the_emulators_pty_streams_at_the_firmwares_time(emulator_built):
    """``ankle-ocp run --rig /dev/pts/N`` or the console's serial rig on an emulator at half real time:
    the host knows nothing of the emulator and follows the board's time from its telemetry
    (hil.serial_rig.BoardClock). On the wall clock the plan ran at twice its speed there."""
    from hil.serial_rig import SerialRig

    plan = _short_plan()
    emu = EmulatorRig(sim_axes=(10.0, 79.0, 42.0, 22.0), speed=0.5)
    try:
        rig = SerialRig(emu.start())
        report, span, wall = _timed_run(rig, plan)
        with SerialRig(emu.port) as again:             # a new connection measures the board afresh
            arm(again)
            tm = again.move_to(6.0, -6.0, speed_dps=30.0)    # 60 deg/s in the firmware's time on the wall clock
            assert not tm.fault and again.status().setpoints_refused == 0
    finally:
        emu.close()
    print(f"\n[board clock] a {plan.duration:.2f} s plan through a plain serial rig on an emulator at 0.5x: "
          f"{span:.2f} s of firmware time, {wall:.1f} s wall, the board's rate {rig.clock.rate:.3f}; "
          f"tracking RMS {report.rms_tracking_deg:.3f} deg")
    assert report.completed and not report.fault
    assert rig.clock.rate == pytest.approx(0.5, abs=0.05)
    assert span == pytest.approx(plan.duration, rel=0.03, abs=0.05)
    assert wall > 1.6 * plan.duration
    assert report.rms_tracking_deg < 0.5
