"""ruckig moves (move_to, soft_stop, OnlineMover) and RigLimits loading."""
from __future__ import annotations

import numpy as np
import pytest

from ankle_ocp.errors import BadInput
from ankle_ocp.checks import finite_differences
from ankle_ocp.limits import RigLimits
from ankle_ocp.moves import GimbalState, OnlineMover, move_duration, move_to, rest_to_rest_path, soft_stop

L = RigLimits()


def within(pos, limits=L, tol=0.01):
    v, a, j = finite_differences(pos, limits.dt)
    return (np.all(np.abs(v) <= limits.vmax * (1 + tol)) and np.all(np.abs(a) <= limits.amax * (1 + tol))
            and np.all(np.abs(j) <= limits.jmax * (1 + tol)))


def test_defaults_documented():
    assert L.max_velocity_dps == (30.0, 30.0) and L.max_acceleration_dps2 == (60.0, 60.0)
    assert L.max_jerk_dps3 == (300.0, 300.0) and L.range_deg == ((-35.0, 35.0), (-35.0, 35.0))
    assert L.control_rate_hz == 100.0 and L.dt == pytest.approx(0.01)


def test_load_rig_toml(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text("[gimbal]\nmax_velocity_dps = [20, 25]\ncontrol_rate_hz = 200\n")
    r = RigLimits.load(p)
    assert r.max_velocity_dps == (20.0, 25.0) and r.control_rate_hz == 200.0 and r.max_jerk_dps3 == (300.0, 300.0)


@pytest.mark.parametrize("body, field", [
    ("max_velocity_dps = [30, 0]", "gimbal.max_velocity_dps[1]"),
    ("max_acceleration_dps2 = [-1, 60]", "gimbal.max_acceleration_dps2[0]"),
    ("max_jerk_dps3 = [300]", "gimbal.max_jerk_dps3"),
    ("control_rate_hz = 0", "gimbal.control_rate_hz"),
    ("range_deg = [[5, 35], [-35, 35]]", "gimbal.range_deg[0]"),
    ("max_speed = 3", "gimbal.max_speed"),
])
def test_bad_rig_fields(tmp_path, body, field):
    p = tmp_path / "rig.toml"
    p.write_text("[gimbal]\n" + body + "\n")
    with pytest.raises(BadInput, match=field.replace("[", r"\[").replace("]", r"\]")):
        RigLimits.load(p)


@pytest.mark.parametrize("start, target", [
    (GimbalState([0, 0]), GimbalState([20, -10])),
    (GimbalState([5, 3], [25, -10], [40, 20]), GimbalState([-15, 12])),
    (GimbalState([0, 0]), GimbalState([0.5, 0])),
])
def test_move_to_respects_limits_and_ends_at_target(start, target):
    tr = move_to(start, target, L)
    assert np.allclose(tr.pos[0], start.position_deg)
    assert np.allclose(tr.pos[-1], target.position_deg, atol=1e-9)
    assert np.allclose(tr.vel[-1], 0, atol=1e-9) and np.allclose(tr.acc[-1], 0, atol=1e-9)
    assert np.all(np.abs(tr.vel) <= L.vmax * 1.0001) and np.all(np.abs(tr.acc) <= L.amax * 1.0001)
    assert np.allclose(np.diff(tr.t), L.dt)
    if start.is_at_rest():
        assert within(tr.pos)


def test_rest_to_rest_path_strings_moves_together():
    """The path design checks against the ROM: one time-synchronised move per leg (both gimbals
    start and stop together, in ruckig's time), stopping at every point."""
    a, b = [0.0, 0.0], [20.0, -10.0]
    t, pos, target, arrive = rest_to_rest_path([b, a], L, start_deg=a)
    assert np.allclose(pos[0], a) and np.allclose(pos[-1], a) and len(arrive) == 3 and set(target) == {0, 1}
    k = np.searchsorted(t, arrive[1])
    assert np.allclose(pos[k], b)
    assert arrive[1] == pytest.approx(np.ceil(move_duration(a, b, L) / L.dt - 1e-9) * L.dt)
    first = pos[: k + 1]
    moving = np.abs(np.diff(first, axis=0)) > 1e-9
    assert moving[0].all() and moving[-1].all()        # both gimbals move from the first to the last period
    assert within(pos)


def test_soft_stop_from_motion_ends_at_rest():
    st = soft_stop(GimbalState([0, 0], [24, -20], [40, -30]), L)  # a state the limits allow
    assert np.allclose(st.vel[-1], 0) and np.allclose(st.acc[-1], 0)
    assert np.all(np.abs(st.acc) <= L.amax * 1.0001) and np.all(np.abs(st.jerk) <= L.jmax * 1.01)
    v = np.diff(st.pos, axis=0) / L.dt
    assert np.all(np.abs(v) <= L.vmax * 1.01)


def test_online_mover_retarget_and_stop():
    m = OnlineMover(L)
    m.set_target([10, 5])
    pos = [m.state.position_deg]
    for _ in range(40):
        pos.append(m.update().position_deg)
    m.set_target([-10, -5])  # retarget mid-motion
    for _ in range(60):
        pos.append(m.update().position_deg)
    m.stop()
    n = 0
    while not m.finished and n < 1000:
        pos.append(m.update().position_deg)
        n += 1
    assert m.finished and m.state.is_at_rest(1e-6)
    p = np.array(pos)
    v = np.diff(p, axis=0) / L.dt
    a = np.diff(p, 2, axis=0) / L.dt ** 2
    assert np.all(np.abs(v) <= L.vmax * 1.01) and np.all(np.abs(a) <= L.amax * 1.01)
    m.set_target([3, -2])
    while not m.finished:
        s = m.update()
    assert np.allclose(s.position_deg, [3, -2]) and s.is_at_rest(1e-9)
