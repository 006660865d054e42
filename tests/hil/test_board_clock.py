"""A serial rig schedules on the board's time as its telemetry stamps it (hil.serial_rig.BoardClock):
the real board keeps real time, the firmware under a slow simulator does not."""
from __future__ import annotations

import random

import pytest

from hil.serial_rig import BoardClock, SerialRig


class _Wall:
    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _stream(clock: BoardClock, wall: _Wall, rate: float, seconds: float, rng: random.Random,
            board0: float = 0.0, hz: float = 100.0, burst_s: float = 0.016) -> float:
    """Frames stamped by a board running at ``rate``, each delayed 0.5 ms to ``burst_s`` (a USB serial
    chip hands them over in bursts); returns the board's time at the end."""
    board, start = board0, wall.t
    while wall.t - start < seconds:
        wall.t += 1.0 / hz
        board += rate / hz
        clock.observe(board, wall.t + rng.uniform(0.0005, burst_s))
        clock.now()
    return board


@pytest.mark.parametrize("rate", [1.0, 0.9, 0.6, 0.35])
def test_the_clock_runs_at_the_boards_rate_whatever_the_links_delays(rate):
    wall, rng = _Wall(), random.Random(7)
    clock = BoardClock(wall=wall)
    board = _stream(clock, wall, rate, 3.0, rng)
    assert clock.rate == pytest.approx(rate, abs=0.004)
    t0, w0 = clock.now(), wall.t
    _stream(clock, wall, rate, 5.0, rng, board0=board)
    assert (clock.now() - t0) / (wall.t - w0) == pytest.approx(rate, abs=0.004)


def test_the_clock_never_runs_ahead_of_the_wall_clock_nor_goes_back():
    wall, rng = _Wall(), random.Random(3)
    clock = BoardClock(wall=wall)
    _stream(clock, wall, 1.02, 3.0, rng)            # a board whose crystal runs fast
    assert clock.rate == 1.0
    last = clock.now()
    for _ in range(300):
        wall.t += 0.01
        clock.observe(rng.uniform(0, 100), wall.t)  # nonsense stamps
        assert clock.now() >= last
        last = clock.now()


def test_without_telemetry_the_clock_goes_on_at_the_wall_clocks_rate():
    """A board that stopped talking must not stop the host's time: the link-lost check runs on it."""
    wall, rng = _Wall(), random.Random(1)
    clock = BoardClock(wall=wall)
    _stream(clock, wall, 0.5, 3.0, rng)
    assert clock.rate == pytest.approx(0.5, abs=0.004)
    t0 = clock.now()
    wall.t += BoardClock.STALL_S + 1.0
    assert clock.now() - t0 == pytest.approx(BoardClock.STALL_S + 1.0)


def test_a_board_that_restarts_is_measured_afresh():
    wall, rng = _Wall(), random.Random(2)
    clock = BoardClock(wall=wall)
    _stream(clock, wall, 0.5, 3.0, rng, board0=500.0)
    before = clock.now()
    board = _stream(clock, wall, 0.8, 0.1, rng)      # its time starts again from 0
    assert clock.rate == 1.0 and clock.now() >= before
    _stream(clock, wall, 0.8, 3.0, rng, board0=board)
    assert clock.rate == pytest.approx(0.8, abs=0.004)


def test_a_serial_rig_stamps_its_frames_on_its_board_clock():
    rig = SerialRig("/dev/null")
    assert isinstance(rig.clock, BoardClock)
    assert rig._stamp() == pytest.approx(rig.clock.now(), abs=0.01)


def test_the_rate_is_measured_within_half_a_second_of_telemetry():
    wall, rng = _Wall(), random.Random(5)
    clock = BoardClock(wall=wall)
    assert not clock.measured and clock.rate == 1.0
    _stream(clock, wall, 0.5, 0.5, rng)
    assert clock.measured and clock.rate == pytest.approx(0.5, abs=0.02)
