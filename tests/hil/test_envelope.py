"""The host's joint-space safety envelope at run time (issue 17 item 1), in the one streaming loop:
an edited plan, a telemetry-only breach and a pattern pose beyond a plausible patient's ROM each
soft-stop, return to neutral slowly and exit 3, with the figures printed (how far past the ROM the
foot got, the margin used). The plan-file checks are bypassed (``run_plan`` called directly) to
show that the host layer stands alone."""
from __future__ import annotations

import numpy as np
import pytest

from ankle_ocp.chain import ChainModel, decompose_orientations, solve_chains
from ankle_ocp.envelope import (COMMAND_TOL_DEG, READING_TOL_DEG, SETPOINT_TOLERANCE_DEG, ModelEnvelope,
                                PopulationEnvelope, _box, prior_points)
from ankle_ocp.formats.plan import Plan
from ankle_ocp.formats.runlog import read_run_log
from ankle_ocp.formats.session import read_session
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from hil.acquire import acquire
from hil.executor import RunAborted, run_plan
from hil.sim_rig import SimRig
from tests.conftest import run_cli

AXES = (10.0, 79.0, 42.0, 22.0)
#: a tight ROM, so that an edit of the plan by x1.5 leaves it
ROM = Rom(df=14.0, pf=12.0, inv=10.0, ev=10.0)


@pytest.fixture(scope="module")
def plans():
    """A dfpf plan (DF 8, PF 10) inside ROM, and the same plan edited smoothly: angles x1.5,
    slowed x1.5 (same speeds), so PF reaches 15 deg against a ROM of 12."""
    from trajectories.planner import plan_protocol
    from trajectories.protocol import Protocol

    proto = Protocol.from_dict({"rest_s": 0.3, "rom_deg": {"df": ROM.df, "pf": ROM.pf, "inv": ROM.inv, "ev": ROM.ev},
                                "exercise": [{"kind": "dfpf", "df_deg": 8, "pf_deg": 10, "reps": 1,
                                              "max_speed_dps": 20}]})
    plan = plan_protocol(PatientModel(*AXES), proto, RigLimits())
    return plan, edited_plan(plan, 1.5)


def edited_plan(plan: Plan, f: float) -> Plan:
    """``plan`` edited smoothly: angles and time scaled by ``f`` (speeds unchanged)."""
    t = np.arange(0.0, plan.t[-1] * f + 1e-9, plan.dt)
    g = np.column_stack([np.interp(t / f, plan.t, plan.gimbal[:, i]) * f for i in range(3)])
    j = np.column_stack([np.interp(t / f, plan.t, plan.joint[:, i]) for i in range(2)])   # the old columns
    seg = [plan.segment[min(int(round(x / f / plan.dt)), len(plan.t) - 1)] for x in t]
    return Plan(t, g, j, seg, plan.dt)


def _figures(rep, label):
    pk = rep.envelope_peak
    print(f"{label}: foot got to {pk['what']} {pk['value_deg']:.2f} deg, {pk['past_deg']:+.2f} deg past its limit "
          f"{pk['limit_deg']:.2f} deg (margin {pk['margin_deg']:.2f} deg); {rep.after_stop}")
    return pk


def test_decomposition_is_the_chain_and_the_envelopes_figures():
    """The measured-pose decomposition gives the chain's own joint angles back (vectorised), and
    the two envelopes describe themselves with their figures."""
    model = PatientModel(*AXES, side="left", ttj_ci95_deg=2.0, stj_ci95_deg=3.0)
    chain = ChainModel.from_patient(model, with_positions=False)
    P = np.random.default_rng(3).uniform(-20, 20, (500, 2))
    states, ok = solve_chains(chain, P[:, 0], P[:, 1])
    ab, res = decompose_orientations(chain, P[:, 0], P[:, 1], np.degrees(states[:, 2]))
    assert ok.all() and np.abs(ab - states[:, :2]).max() < 1e-9 and res.max() < 1e-6
    env = ModelEnvelope(model, Rom())
    r = Rom()
    assert env.margin_deg == pytest.approx(1.0 + max(r.df, r.pf, r.inv, r.ev) * np.sin(np.radians(3.0)))
    pop = PopulationEnvelope(Rom())
    assert "population" in pop.describe() and "model" in env.describe()
    # the batched population check is the worst of the plausible patients' own chains, pose by pose
    poses = np.random.default_rng(4).uniform(-12, 12, (40, 2))
    each = [ModelEnvelope(m, Rom(), tolerance_deg=0.0) for m in prior_points()]
    for p, t in poses:
        worst = max(e.setpoints([p], [t]).past_deg for e in each)
        # judged by its most favourable version within half a count (command) or one count (reading)
        for tol, got in ((COMMAND_TOL_DEG, pop.setpoints([p], [t])), (READING_TOL_DEG, pop.measured([p], [t], [0.0]))):
            limit = SETPOINT_TOLERANCE_DEG if tol == COMMAND_TOL_DEG else pop.margin_deg
            box = [max(e.setpoints([p + dp], [t + dt]).past_deg for e in each) for dp, dt in _box(tol)]
            assert got.past_deg == pytest.approx(worst if worst <= limit else min(box), abs=1e-9)
    print(f"model envelope margin {env.margin_deg:.2f} deg; population margin {pop.margin_deg:.2f} deg measured, "
          f"both {SETPOINT_TOLERANCE_DEG:.2f} deg commanded")


def test_edited_plan_is_stopped_by_the_envelope_at_run_time(plans, tmp_path):
    plan, edited = plans
    model, limits = PatientModel(*AXES), RigLimits()
    env = ModelEnvelope(model, ROM)
    assert not env.setpoints(plan.psi_deg, plan.theta_deg).breached        # the plan as planned is inside
    first = env.setpoints(edited.psi_deg, edited.theta_deg)
    assert first.breached and first.what == "PF"
    rig = SimRig(sim_axes=AXES, realtime=False)
    log = tmp_path / "log.csv"
    with pytest.raises(RunAborted) as ei:
        run_plan(rig, edited, limits, log, model=model, envelope=env, echo=None)
    msg = str(ei.value)
    assert ei.value.exit_code == 3 and "joint-space envelope" in msg and "PF" in msg and "past the ROM PF 12" in msg
    assert "back at neutral" in msg and "\n" not in msg
    rep = ei.value.report
    pk = _figures(rep, "edited plan, sim")
    lg = read_run_log(log)
    phase = np.array(lg["phase"])
    assert (phase == "stop").sum() > 5 and (phase == "park").sum() > 20
    # no setpoint past the envelope was sent: the stream stopped at the sample before it
    moving = (phase == "plan") | (phase == "approach")
    sent = env.setpoints(lg["psi_cmd_deg"][moving], lg["theta_cmd_deg"][moving])
    assert not sent.breached and first.index - 100 < rep.n_streamed <= first.index
    # nor during the soft stop: it starts early enough; the foot (measured) stays within the margin
    stop = phase == "stop"
    assert not env.setpoints(lg["psi_cmd_deg"][stop], lg["theta_cmd_deg"][stop]).breached
    assert pk["past_deg"] <= pk["margin_deg"]
    # the park is slow and ends at neutral; the summary names the envelope
    park = np.column_stack([lg["psi_cmd_deg"], lg["theta_cmd_deg"]])[phase == "park"]
    assert np.abs(np.diff(park, axis=0)).max() / plan.dt <= 10.0 + 1e-6
    assert np.abs(park[-1]).max() < 1e-6
    tr = rig.truth()
    assert abs(tr["psi"]) < 0.3 and abs(tr["theta"]) < 0.3 and not rig.enabled
    assert any(c.startswith("envelope: model") for c in lg.comments)
    assert any("joint-space envelope" in c and "stopped" in c for c in lg.comments)


@pytest.mark.parametrize("f", [1.25, 1.3, 2.0])
def test_an_edited_plan_never_takes_the_foot_past_rom_plus_margin(plans, tmp_path, f):
    """Whatever the edit, the foot stops before it passes the ROM by more than the margin: a
    command may pass the ROM by SETPOINT_TOLERANCE_DEG only, so the servo's error has the margin."""
    plan, _ = plans
    edited = edited_plan(plan, f)
    model, limits = PatientModel(*AXES), RigLimits()
    env = ModelEnvelope(model, ROM)
    rig = SimRig(sim_axes=AXES, realtime=False)
    with pytest.raises(RunAborted) as ei:
        run_plan(rig, edited, limits, tmp_path / "log.csv", model=model, envelope=env, echo=None)
    assert ei.value.exit_code == 3 and "joint-space envelope" in str(ei.value)
    pk = _figures(ei.value.report, f"edited plan x{f:g}, sim")
    assert pk["past_deg"] <= env.margin_deg
    lg = read_run_log(tmp_path / "log.csv")
    cmd = np.column_stack([lg["psi_cmd_deg"], lg["theta_cmd_deg"]])
    assert env.setpoints(cmd[:, 0], cmd[:, 1]).past_deg <= SETPOINT_TOLERANCE_DEG


def test_telemetry_only_breach_stops(plans, tmp_path):
    """Setpoints inside the ROM, the measured pose not: the platform encoder slips by 15 deg mid-run
    (the servo does not use it), and the measured orientation leaves the envelope."""
    plan, _ = plans
    model, limits = PatientModel(*AXES), RigLimits()
    env = ModelEnvelope(model, ROM)
    rig = SimRig(sim_axes=AXES, realtime=False)
    rig.at(2.5, lambda r: r.shift_encoder("phi", 15.0))
    with pytest.raises(RunAborted) as ei:
        run_plan(rig, plan, limits, tmp_path / "log.csv", model=model, envelope=env, echo=None)
    msg = str(ei.value)
    assert ei.value.exit_code == 3 and "joint-space envelope: measured" in msg, msg
    pk = _figures(ei.value.report, "telemetry-only breach, sim")
    assert pk["measured"] and pk["past_deg"] > pk["margin_deg"]
    assert ei.value.report.n_streamed < len(plan)
    tr = rig.truth()
    assert abs(tr["psi"]) < 0.3 and abs(tr["theta"]) < 0.3       # the mechanism itself went back to neutral


def test_acquire_with_the_population_envelope_stops_on_a_pose_beyond_a_plausible_patients_rom(tmp_path):
    rom = Rom(20.0, 40.0, 30.0, 15.0)
    pose = np.array([10.0, 10.0])                                 # a corner of the paper pattern
    # some plausible patient of the prior would be taken past the ROM there (EV of the mean patient)
    worst = max(ModelEnvelope(m, rom, tolerance_deg=0.0).setpoints([pose[0]], [pose[1]]).past_deg
                for m in prior_points())
    print(f"pose {pose}: a plausible patient goes {worst:.2f} deg past the ROM")
    assert worst > 0
    env = PopulationEnvelope(rom)
    rig = SimRig(sim_axes=AXES, realtime=False)
    out = tmp_path / "s.csv"
    with pytest.raises(RunAborted) as ei:
        acquire(rig, np.array([[3.0, 0.0], [0.0, 3.0], pose]), out, envelope=env, echo=None)
    msg = str(ei.value)
    assert ei.value.exit_code == 3 and "for the plausible patient" in msg and "\n" not in msg, msg
    s = read_session(out)
    assert s.n == 2                                               # the samples before the stop are kept
    text = out.read_text()
    assert "# envelope: population" in text and "stopped after 2 of 3 samples: joint-space envelope" in text
    assert "after the stop: soft stop, then back to neutral" in text
    tr = rig.truth()
    assert abs(tr["psi"]) < 0.3 and abs(tr["theta"]) < 0.3 and not rig.enabled
    print(msg)


def test_acquire_cli_states_the_envelope_and_refuses_a_path_past_it(tmp_path, capsys, fast_rig):
    ok, bad = tmp_path / "ok.csv", tmp_path / "bad.csv"
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--pattern", "grid:3:2", "--rom", "20,40,30,15",
                            "--out", ok], capsys)
    assert rc == 0, err
    assert "# envelope: population" in ok.read_text() and "PF 40 /" in ok.read_text()
    # always on: without --rom the project's default ROM, and the paper's pattern is refused (it takes
    # plausible patients far past a normal ROM), with what to do instead
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--pattern", "paper", "--out", bad], capsys)
    assert rc == 2 and "joint-space envelope" in err and "nothing was moved" in err and "ankle-ocp session" in err, err
    assert len(err.strip().splitlines()) == 1 and not bad.exists()
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--pattern", "grid:3:2", "--out", ok, "--force"], capsys)
    assert rc == 0 and "# envelope: population" in ok.read_text() and "PF 50 /" in ok.read_text(), err
    # a model of this patient: the envelope about its axes
    model = tmp_path / "m.json"
    PatientModel(*AXES, ttj_ci95_deg=1.0, stj_ci95_deg=2.0).save(model)
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--pattern", "grid:3:2", "--model", model, "--out", ok,
                            "--force"], capsys)
    assert rc == 0 and "# envelope: model" in ok.read_text(), err
    # a model with its covariance (what identify writes): every patient its estimate allows, the
    # second design's prior points (mean and +-2 sd of the sd inflated x2)
    cov = tmp_path / "cov.json"
    PatientModel(*AXES, ttj_ci95_deg=1.0, stj_ci95_deg=2.0,
                 extra={"covariance_axes_deg2": np.diag([0.25, 0.25, 1.0, 1.0]).tolist()}).save(cov)
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--pattern", "grid:3:2", "--model", cov, "--out", ok,
                            "--force"], capsys)
    assert rc == 0 and "# envelope: population (the joint angles of each plausible patient of the estimate of cov.json times the anatomy prior" \
        in ok.read_text(), err
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--pattern", "grid:3:2", "--model", model, "--side", "left",
                            "--out", bad], capsys)
    assert rc == 2 and "right foot" in err and not bad.exists(), err
    # no patient on the rig: said in the session and on stderr; not with a ROM
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--pattern", "paper", "--no-envelope", "--out", bad], capsys)
    assert rc == 0 and "# envelope: none (no patient on the rig" in bad.read_text() and "never use it with a patient" in out
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--no-envelope", "--rom", "20,40,30,15", "--out", bad,
                            "--force"], capsys)
    assert rc == 2 and "--no-envelope" in err, err


def test_breach_during_run_on_the_emulator_soft_stops_and_parks_exit_3(emulator_built, plans, tmp_path):
    """The real firmware under simavr (real time, a few seconds)."""
    from hil.emulator_rig import EmulatorRig

    _, edited = plans
    model, limits = PatientModel(*AXES), RigLimits()
    env = ModelEnvelope(model, ROM)
    rig = EmulatorRig(sim_axes=AXES, build=False)
    log = tmp_path / "log.csv"
    with pytest.raises(RunAborted) as ei:
        run_plan(rig, edited, limits, log, model=model, envelope=env, echo=None)
    msg = str(ei.value)
    assert ei.value.exit_code == 3 and "joint-space envelope" in msg and "PF" in msg and "back at neutral" in msg, msg
    _figures(ei.value.report, "edited plan, emulator")
    lg = read_run_log(log)
    phase = np.array(lg["phase"])
    assert (phase == "stop").sum() > 5 and (phase == "park").sum() > 20
    # what the host commanded (plan, soft stop and park) stayed inside the ROM (to the setpoint
    # tolerance), and the foot, measured by the real firmware's encoders, within ROM + margin
    cmd = np.column_stack([lg["psi_cmd_deg"], lg["theta_cmd_deg"]])
    assert not env.setpoints(cmd[:, 0], cmd[:, 1]).breached
    assert ei.value.report.envelope_peak["past_deg"] <= env.margin_deg
    park = cmd[phase == "park"]
    assert np.abs(np.diff(park, axis=0)).max() / edited.dt <= 10.0 + 1e-6 and np.abs(park[-1]).max() < 1e-6
    assert lg["fault"].max() == 0 and lg["enabled"][phase == "park"].min() == 1
