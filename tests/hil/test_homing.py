"""Homing and a zero the host can vouch for (issue 17 item 4, docs/safety.md H1/H2): ``ankle-ocp home``,
and ``run``/``acquire`` refused (exit 2, before anything moves) after a reset, another program's
session or a move since the last confirmed zero. The twin with its simulated clock, and the real
firmware under simavr, where a power cycle is a new emulator started where the old plant stood."""
import gc
import json

import numpy as np
import pytest

from tests.conftest import run_cli
from ankle_ocp.formats.plan import read_plan
from ankle_ocp.formats.runlog import read_run_log
from ankle_ocp.limits import RigLimits
from hil import rig as rigs
from hil.continuous import sweep_plan
from hil.emulator_rig import EmulatorRig
from hil.executor import run_plan
from hil.homing import NEUTRAL_TOL_DEG, NotHomed, ZeroStore, assess, check_zero, home, zero_checked
from hil.sim_rig import SimRig

LIMITS = RigLimits()
PLAN = sweep_plan(np.array([[6.0, 4.0], [-5.0, 3.0]]), LIMITS)     # a few seconds, back to neutral
YES = lambda text: True  # noqa: E731  (the operator's confirmation)


@pytest.fixture
def store(tmp_path):
    return ZeroStore(tmp_path / "state")


def leave_at(rig, psi, theta, store, rig_id="rig-1"):
    """What an aborted run does: move under the zero check and stop there, the host storing the pose."""
    with zero_checked(rig, store, rig_id, "run", echo=None):
        rig.set_bounds((min(0, psi) - 2, max(0, psi) + 2), (min(0, theta) - 2, max(0, theta) + 2))
        rig.enable()
        rig.move_to(psi, theta, speed_dps=10.0, settle_tol_deg=0.3)
        for _ in range(30):
            rig.heartbeat()
            rig.next_telemetry()
        rig.disable()
        return rig.truth()


def homed_twin(store) -> SimRig:
    """A twin homed at its true neutral (link closed, the board stays powered)."""
    rig = SimRig(realtime=False)
    home(rig, store, "rig-1", YES, echo=None)
    rig.close()
    return rig


def power_cycle(rig: SimRig, **kw) -> SimRig:
    """The same twin after a reset: the gimbals where they stood (worm gears), counts from 0 there."""
    t = rig.truth()
    return SimRig(realtime=False, start_deg=(t["psi"], t["theta"]), **kw)


def test_home_zeros_a_twin_at_neutral_and_run_then_passes(store):
    rig = SimRig(realtime=False)
    with pytest.raises(NotHomed, match="no confirmed zero"):
        check_zero(rig, store, "rig-1", "run")
    rig.close()
    assert not rig.telemetry().zeroed
    res = home(rig, store, "rig-1", YES, echo=None)
    assert rig.telemetry().zeroed and res.reading_deg == (0.0, 0.0, 0.0)
    rig.close()
    s = json.loads(store.path("rig-1").read_text())
    assert s["confirmed"] and s["last"]["pose_deg"] == [0.0, 0.0, 0.0] and s["zero"]["session"] == s["last"]["session"]
    with zero_checked(rig, store, "rig-1", "run", echo=None):
        rep = run_plan(rig, PLAN, LIMITS, None, zero=False, echo=None)
    assert rep.completed
    s2 = json.loads(store.path("rig-1").read_text())
    assert s2["confirmed"] and s2["last"]["by"] == "run" and s2["last"]["session"] == s["last"]["session"] + 1
    check_zero(rig, store, "rig-1", "run")            # the pose stored at the end is the one read now
    rig.close()


def test_the_jog_moves_with_the_collector_kept_off_what_existed_before_it(store):
    """H46 for the homing jog as for run and acquire: every setpoint is sent with the objects from
    before the motion frozen out of the cyclic collector (hil.stream.quiet_gc), unfrozen after."""
    rig = homed_twin(store)
    frozen: list[int] = []
    send = rig.send_setpoint

    def watched(*a, **kw):
        frozen.append(gc.get_freeze_count())
        return send(*a, **kw)

    rig.send_setpoint = watched
    home(rig, store, "rig-1", YES, jog=(0.3, -0.3), echo=None)
    assert len(frozen) >= 2 and min(frozen) > 0 and gc.get_freeze_count() == 0
    assert abs(rig.truth()["psi"] - 0.3) < 0.2


def test_off_neutral_start_is_refused_before_any_motion_then_runs_after_home_at_true_neutral(
        store, plan_files, tmp_path, capsys, monkeypatch):  # noqa: F811
    """The issue's case: the rig stands 12 deg off neutral and the board restarts there (DTR, power):
    `run` is refused before anything moves; `home` refuses to zero there, jogs back, and the plan runs."""
    a = homed_twin(store)
    leave_at(a, 12.0, 0.0, store)                      # a stop left it 12 deg off neutral
    b = power_cycle(a)
    assert abs(b.truth()["psi"] - 12.0) < 0.3
    monkeypatch.setattr(rigs, "open_rig", lambda spec, sim_axes, **kw: b)    # this very board, not a new twin
    run = ["run", plan_files[0], "--rig", "sim", "--rig-id", "rig-1", "--state-dir", store.root]
    rc, _, err = run_cli(run + ["--log", tmp_path / "l1.csv"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "reset" in err and "home" in err and "nothing was moved" in err
    assert b.truth()["t"] < 0.1 and abs(b.truth()["psi"] - 12.0) < 0.3 and not b.enabled   # not moved
    assert not (tmp_path / "l1.csv").exists()
    # home refuses to zero here: from the pose the host saw last, it stands 12 deg off neutral
    with pytest.raises(NotHomed, match=r"psi 12\.\d\d.*--jog -12\.\d\d,"):
        home(b, store, "rig-1", YES, echo=None)
    assert not b.telemetry().zeroed
    home(b, store, "rig-1", YES, jog=(-12.0, 0.0), echo=None)
    b.close()
    err_psi = b.truth()["psi"] - b.telemetry().psi_deg
    print(f"sim: zeroed at true psi {b.truth()['psi']:.3f}, theta {b.truth()['theta']:.3f} deg")
    assert abs(b.truth()["psi"]) < NEUTRAL_TOL_DEG[0] and abs(b.truth()["theta"]) < NEUTRAL_TOL_DEG[1]   # true neutral
    rc, out, err = run_cli(run + ["--log", tmp_path / "l2.csv"], capsys)
    assert rc == 0, err
    plan_psi = read_plan(plan_files[0], LIMITS).psi_deg
    true_psi = np.asarray(read_run_log(tmp_path / "l2.csv")["psi_deg"], float) + err_psi   # counts off by the homing error
    print(f"after homing: true psi {true_psi.min():.2f} .. {true_psi.max():.2f} deg, "
          f"plan {plan_psi.min():.2f} .. {plan_psi.max():.2f} deg")
    assert plan_psi.min() - 1.0 < true_psi.min() and true_psi.max() < plan_psi.max() + 1.0
    assert abs(b.truth()["psi"] - err_psi - b.telemetry().psi_deg) < 0.3


def test_a_reset_between_home_and_run_is_refused(store):
    a = homed_twin(store)
    b = power_cycle(a)                                 # at neutral: the counts agree, the reset does not
    with pytest.raises(NotHomed, match="reset"):
        check_zero(b, store, "rig-1", "acquire")
    assert json.loads(store.path("rig-1").read_text())["confirmed"] is False
    b.close()
    with pytest.raises(NotHomed, match="not homed|reset"):   # stays refused until homed again
        check_zero(b, store, "rig-1", "run")
    b.close()
    home(b, store, "rig-1", YES, echo=None)            # the last pose was neutral: homing is allowed
    b.close()
    check_zero(b, store, "rig-1", "run")
    b.close()


def test_a_stored_pose_mismatch_or_another_programs_session_is_refused(store):
    rig = homed_twin(store)
    s = json.loads(store.path("rig-1").read_text())
    s["last"]["counts_deg"][0] = s["last"]["pose_deg"][0] = 0.75      # the host saw psi 0.75 last
    store.save("rig-1", s)
    with pytest.raises(NotHomed, match=r"psi moved 0\.75 deg since"):
        check_zero(rig, store, "rig-1", "run")
    rig.close()
    home(rig, store, "rig-1", YES, echo=None)
    rig.close()
    rig.connect()                                      # another program's session the host never saw
    rig.close()
    with pytest.raises(NotHomed, match="another program had 1 session"):
        check_zero(rig, store, "rig-1", "run")
    rig.close()


def test_home_refuses_when_phi_is_far_from_zero(store):
    rig = homed_twin(store)
    leave_at(rig, 5.0, 6.0, store)
    phi = rig.telemetry().phi_deg
    with pytest.raises(NotHomed, match=r"phi -?\d+\.\d\d deg from the confirmed neutral, not at neutral") as ei:
        home(rig, store, "rig-1", YES, echo=None)
    print(f"refused with phi {phi:.2f} deg: {ei.value}")
    assert abs(phi) > 1.0 and not json.loads(store.path("rig-1").read_text())["confirmed"]
    rig.close()
    # phi alone: the host saw the platform 2 deg off last, then the board restarted at neutral
    s = json.loads(store.path("rig-1").read_text())
    s["last"].update(pose_deg=[0.0, 0.0, 2.0], counts_deg=[0.0, 0.0, 2.0])
    store.save("rig-1", s)
    with pytest.raises(NotHomed, match=r"phi 2\.00 deg from the confirmed neutral"):
        home(SimRig(realtime=False), store, "rig-1", YES, echo=None)


def test_assess_rules():
    st = {"confirmed": True, "last": {"session": 3, "millis": 5000, "zeroed": True,
                                      "counts_deg": [1.0, 0.0, 0.5], "pose_deg": [1.0, 0.0, 0.5]}}
    assert assess(st, 4, 6000, True, (1.0, 0.0, 0.5)).trusted
    assert not assess(st, 4, 6000, True, (1.5, 0.0, 0.5)).trusted                        # moved
    for args in ((3, 6000, True), (4, 4000, True), (4, 6000, False)):                      # restarted
        assert "reset" in assess(st, *args, (0.0, 0.0, 0.0)).reason
    a = assess(st, 1, 100, False, (0.25, 0.0, 0.0))
    assert a.estimate == (1.25, 0.0, 0.5) and not a.trusted     # first session after a reset: pose known
    assert assess(st, 2, 100, True, (0.0, 0.0, 0.0)).estimate is None   # someone else's session since
    assert "another program" in assess(st, 6, 9000, True, (1.0, 0.0, 0.5)).reason


def test_cli_home_and_run_refusal(tmp_path, capsys, monkeypatch):
    made = []

    def factory(spec, sim_axes, **kw):
        kw.pop("realtime", None)
        made.append(SimRig(sim_axes=sim_axes, realtime=False, **kw))
        return made[-1]

    monkeypatch.setattr(rigs, "open_rig", factory)
    state = tmp_path / "state"
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--confirm", "--out", tmp_path / "s.csv"], capsys)
    assert rc == 2 and "--confirm" in err and "--home" in err
    rc, out, err = run_cli(["home", "--rig", "sim", "--sim-fast", "--state-dir", state, "--confirm"], capsys)
    assert rc == 0 and "homed" in out and "confirmed by --confirm" in out, err
    rc, _, err = run_cli(["home", "--rig", "sim", "--sim-fast", "--state-dir", state, "--jog", "20,0", "--confirm"], capsys)
    assert rc == 2 and "--jog" in err and len(err.strip().splitlines()) == 1
    rc, _, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--sim-fast", "--state-dir", state, "--out", tmp_path / "s.csv"],
                         capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "add --home" in err and "nothing was moved" in err
    assert not made[-1].enabled and made[-1].truth()["t"] < 0.1 and not (tmp_path / "s.csv").exists()
    rc, out, err = run_cli(["acquire", "--no-envelope", "--rig", "sim", "--sim-fast", "--state-dir", state, "--home", "--confirm",
                            "--pattern", "grid:5:2", "--out", tmp_path / "s.csv"], capsys)
    assert rc == 0, err
    assert json.loads((state / "rig-sim.json").read_text())["last"]["by"] == "acquire"
    rc, out, _ = run_cli(["home", "--help"], capsys)
    assert rc == 0 and "sole flat" in out and "phi" in out


def test_emulator_reset_off_neutral_refused_then_homed_at_true_neutral_runs(emulator_built, store):
    """The real firmware: its zeroed flag and session counter reveal the reset of a power cycle 12 deg
    off neutral; home refuses there, jogs back, zeros at the true neutral, and the plan runs."""
    a = EmulatorRig()
    try:
        a.connect()
        assert not a.next_telemetry().zeroed
        home(a, store, "emu-1", YES, echo=None)
        assert a.next_telemetry().zeroed
        t = leave_at(a, 12.0, 0.0, store, "emu-1")     # a new session on the same running board
    finally:
        a.close()
    b = EmulatorRig(start_deg=(t["psi"], t["theta"]))
    try:
        with pytest.raises(NotHomed, match="reset"):
            check_zero(b, store, "emu-1", "run")
        assert abs(b.truth()["psi"] - 12.0) < 0.3 and not b.next_telemetry().enabled
        with pytest.raises(NotHomed, match=r"psi 1[12]\.\d\d"):
            home(b, store, "emu-1", YES, echo=None)
        home(b, store, "emu-1", YES, jog=(-12.0, 0.0), echo=None)
        truth = b.truth()                              # within the three half-counts the chain of readings allows
        print(f"emulator: zeroed at true psi {truth['psi']:.3f}, theta {truth['theta']:.3f} deg")
        assert abs(truth["psi"]) < NEUTRAL_TOL_DEG[0] and abs(truth["theta"]) < NEUTRAL_TOL_DEG[1]
        with zero_checked(b, store, "emu-1", "run", echo=None):
            rep = run_plan(b, PLAN, LIMITS, None, zero=False, echo=None)
        assert rep.completed
    finally:
        b.close()
