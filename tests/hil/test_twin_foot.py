"""The twin's foot: a pose the foot cannot take, and one beyond its range of motion, stop the
motion at the firmware's current limit (back-off, then overload; never a recorded sample at a
frozen platform yaw), and ``acquire`` then stops softly with the samples so far kept (hazards H14
and H30 of docs/safety.md)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ankle_ocp.chain import ChainError, ChainModel, joint_jacobian, solve_chain, solve_chains
from ankle_ocp.formats.session import read_session
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from hil.acquire import acquire
from hil.base import DEFAULT_SIM_AXES
from hil.executor import RunAborted
from hil.sim_rig import SimRig
from hil.twin.plant import passive_moment
from tests.conftest import run_cli
from tests.helpers import track_truth

UNREACHABLE = (0.0, 35.0)           #: no foot with the default axes points its long axis there
ROM = Rom(20.0, 50.0, 35.0, 15.0)   #: the protocol's default ROM, as the hidden foot's own
BEYOND_EV = (0.0, -20.0)            #: eversion 29 deg with the default axes: 14 deg past EV 15


def _chain():
    return ChainModel.from_patient(PatientModel(*DEFAULT_SIM_AXES), with_positions=False)


def test_the_cases_are_what_they_claim():
    chain = _chain()
    with pytest.raises(ChainError, match="no ankle pose"):
        solve_chain(chain, chain.create_data(), *UNREACHABLE)
    pose = solve_chain(chain, chain.create_data(), *BEYOND_EV)
    (a_lo, a_hi), (b_lo, b_hi) = ROM.joint_limits_deg(PatientModel(*DEFAULT_SIM_AXES))
    assert pose.beta_deg < b_lo - 10.0 and a_lo < pose.alpha_deg < a_hi      # eversion only, far past


def test_joint_jacobian_matches_finite_differences():
    chain = _chain()
    for psi, theta in ((0.0, 0.0), (10.0, -5.0), (-20.0, 15.0), (5.0, 25.0)):
        data = chain.create_data()
        pose = solve_chain(chain, data, psi, theta)
        h, fd = 1e-5, np.zeros((2, 2))
        for k, (dp, dt) in enumerate(((h, 0.0), (0.0, h))):
            ends = []
            for sgn in (1.0, -1.0):
                d = chain.create_data()
                d.alpha, d.beta = data.alpha, data.beta
                ends.append(solve_chain(chain, d, psi + sgn * dp, theta + sgn * dt))
            fd[:, k] = [(ends[0].alpha_deg - ends[1].alpha_deg) / (2 * h), (ends[0].beta_deg - ends[1].beta_deg) / (2 * h)]
        assert np.abs(joint_jacobian(chain, pose) - fd).max() < 1e-7, (psi, theta)


def test_passive_moment_rises_to_tens_of_newton_metres_over_a_few_degrees():
    assert passive_moment(0.0) == 0.0 and passive_moment(-5.0) == 0.0
    assert 5.0 < passive_moment(2.0) < 8.0 and 30.0 < passive_moment(4.0) < 60.0


@pytest.mark.trips
def test_an_unreachable_pose_stalls_the_gimbal_and_acquire_stops_exit_3(tmp_path, capsys, fast_rig):
    made, _ = fast_rig
    pat = tmp_path / "pattern.csv"
    pat.write_text("psi_deg,theta_deg\n5,5\n0,-5\n0,35\n3,3\n")
    out = tmp_path / "s.csv"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--pattern", pat, "--out", out], capsys)
    assert rc == 3 and len(err.strip().splitlines()) == 1 and "backed off the theta gimbal" in err, err
    s = read_session(out)                                   # the two samples before it, kept
    assert s.n == 2 and s.header.stopped and "backed off the theta gimbal" in s.header.stopped
    assert np.allclose(s.theta_deg, [5.0, -5.0], atol=0.25)
    t = made[0].truth()
    print(f"\n[foot] unreachable (0, 35) deg: {t['stopped']:.0f} ticks held back, then the back-off "
          f"(overload_theta), parked: theta {t['theta']:.2f} deg")
    assert t["stopped"] > 0 and made[0].firmware.overloads == 1 and t["duty_theta"] == 0.0 and not made[0].enabled
    assert "back at neutral" in err and abs(t["theta"]) < 0.5


@pytest.mark.trips
def test_the_gimbals_never_enter_a_pose_the_foot_cannot_take():
    rig = SimRig(realtime=False)
    seen = track_truth(rig)
    with pytest.raises(RunAborted, match="backed off the theta gimbal"):
        acquire(rig, np.array([(5.0, 5.0), (10.0, 31.0), (0.0, 0.0)]), None, echo=None)
    psi, theta = np.array([[t["psi"] for t in seen], [t["theta"] for t in seen]])
    _, ok = solve_chains(_chain(), psi, theta, steps=40, min_conditioning=0.0)
    print(f"\n[foot] {len(seen)} looks, highest theta {theta.max():.2f} deg, all reachable: {bool(ok.all())}")
    assert ok.all() and theta.max() > 20.0


@pytest.mark.trips
def test_beyond_the_rom_the_foot_resists_until_the_current_limit_backs_it_off():
    rig = SimRig(realtime=False, foot_rom=ROM)
    seen = track_truth(rig)
    with pytest.raises(RunAborted, match="backed off the theta gimbal") as ei:
        acquire(rig, np.array([(5.0, 5.0), (0.0, -5.0), BEYOND_EV, (3.0, 3.0)]), None, echo=None)
    assert "after 2 of 4 samples" in str(ei.value)
    ev = max(-t["beta"] for t in seen)                        # β < 0 is eversion for this foot
    moment = max(abs(t["m_beta"]) for t in seen)
    load = max(abs(t["load_theta"]) for t in seen)
    backoff = [t for t in seen if t["backoff"]]
    print(f"\n[foot] commanded EV 29 deg against a ROM of 15: stopped at EV {ev:.2f} deg, "
          f"passive moment {moment:.1f} N m, {load:.1f} N m on the theta gimbal, backed off to EV "
          f"{-backoff[-1]['beta']:.2f} deg / {abs(backoff[-1]['m_beta']):.2f} N m, then overload_theta")
    assert 15.5 < ev < 17.0 and 1.0 < moment < 6.0 and load > 1.5
    assert abs(backoff[-1]["m_beta"]) < 0.1 * moment          # the back-off unloaded the foot
    assert "back at neutral" in str(ei.value)               # the overload cleared in the homing state, parked
    end = seen[-1]
    assert abs(end["beta"]) < 0.5 and end["m_beta"] == 0.0 and not rig.enabled
    # without the ROM the same pose is reached and recorded: the stiffness is what stopped it
    free = SimRig(realtime=False)
    s = acquire(free, np.array([(5.0, 5.0), (0.0, -5.0), BEYOND_EV]), None, echo=None)
    assert s.n == 3 and abs(s.theta_deg[2] - BEYOND_EV[1]) <= 0.25


def test_inside_the_rom_the_foot_changes_nothing():
    pattern = np.array([(5.0, 5.0), (0.0, -9.0), (-8.0, 6.0), (0.0, 0.0)])
    runs = []
    for rom in (None, ROM):
        rig = SimRig(realtime=False, seed=4, foot_rom=rom)
        seen = track_truth(rig)
        s = acquire(rig, pattern, None, echo=None)
        runs.append((np.column_stack([s.psi_deg, s.theta_deg, s.phi_deg, s.t_s]), seen))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert all(t["m_alpha"] == t["m_beta"] == 0.0 for t in runs[1][1])
    assert max(-t["beta"] for t in runs[1][1]) > 12.0        # it did come within the watch band of EV 15


def test_sim_rom_is_bad_input_off_the_simulated_rigs(tmp_path, capsys, fast_rig):
    out = tmp_path / "s.csv"
    for args, word in ((["--rig", "/dev/ttyACM0", "--sim-rom", "20,50,35,15"], "sim or emulator only"),
                       (["--rig", "sim", "--sim-rom", "20,50,35"], "--sim-rom"),
                       (["--rig", "emulator", "--sim-rom", "20,50,0,15"], "--sim-rom")):
        rc, _, err = run_cli(["acquire", "--no-envelope", *args, "--out", out], capsys)
        assert rc == 2 and word in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists() and not fast_rig[0]


@pytest.mark.trips
def test_sim_rom_on_the_command_line_stops_the_acquisition(tmp_path, capsys, fast_rig):
    pat = tmp_path / "pattern.csv"
    pat.write_text(f"psi_deg,theta_deg\n5,5\n{BEYOND_EV[0]:g},{BEYOND_EV[1]:g}\n")
    out = tmp_path / "s.csv"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--sim-rom", "20,50,35,15", "--pattern", pat, "--out", out],
                         capsys)
    assert rc == 3 and "backed off the theta gimbal" in err, err
    s = read_session(out)
    assert s.n == 1 and s.header.stopped and any("foot ROM 20,50,35,15" in c for c in s.comments)
    assert math.isclose(s.theta_deg[0], 5.0, abs_tol=0.25)


@pytest.mark.trips
def test_a_run_past_the_foots_rom_stops_exit_3_with_the_log(plan_files, tmp_path, capsys, fast_rig):  # noqa: F811
    """The plan takes the foot to PF 10 deg; this foot's own ROM ends at PF 4: the run stops
    softly (the host's tracking check or the firmware's back-off at the current limit, whichever
    comes first)."""
    plan_path, _ = plan_files
    made, events = fast_rig
    pf: list[float] = []

    def look(r: SimRig) -> None:
        pf.append(r.truth()["alpha"])                 # PF = +α for this foot (s_df = -1)
        r.after(0.005, look)

    events.append((0.0, look))
    log = tmp_path / "log.csv"
    rc, _, err = run_cli(["run", plan_path, "--rig", "sim", "--sim-rom", "20,4,35,15", "--log", log], capsys)
    print(f"\n[foot] run against PF 4: peak PF {max(pf):.2f} deg; {err.strip()}")
    assert rc == 3 and len(err.strip().splitlines()) == 1 and ("tracking" in err or "backed off" in err), err
    assert not made[0].enabled and "stopped" in log.read_text()
    assert 4.0 < max(pf) < 7.0
    pf.clear()
    rc, _, err = run_cli(["run", plan_path, "--rig", "sim", "--sim-rom", "20,50,35,15", "--log", log, "--force"],
                         capsys)
    assert rc == 0 and max(pf) > 9.0, err                        # the same plan inside the foot's ROM
