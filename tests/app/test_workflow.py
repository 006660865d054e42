"""The whole workflow end to end (issue 5): synthetic patient → acquire → identify → plan → run → report.

``sim`` runs on the simulated clock (seconds); the emulator test runs the real firmware under simavr
in real time with a very short protocol (its name contains ``emulator``: ``-k 'not emulator'`` skips it;
about 30 s).
"""
from __future__ import annotations

import datetime
import json

import pytest

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from ankle_ocp.app.session_folder import FILES, TWO_STAGE_FILES, SessionFolder
from ankle_ocp.formats.session import read_session
from ankle_ocp.model import rig_axes
from ankle_ocp.app.workflow import DEMO_AXES, DEMO_SIDE, prepare_folder, run_demo
from tests.conftest import run_cli
from tests.helpers import schema_errors
from ankle_ocp.rom import Rom
from trajectories.protocol import Exercise, Protocol


def test_sim_workflow_writes_every_stage(demo):
    sf = demo.folder
    for key in FILES:
        # the designed session: its sessions stand for session.csv; a run refines the model only for a patient
        if key not in ("session", "model_refined"):
            assert sf.has(key), f"{FILES[key]} missing"
    for key in TWO_STAGE_FILES:
        assert sf.has(key), f"{TWO_STAGE_FILES[key]} missing"
    names = [p.name for p in sf.session_files()]
    # the demo's patient is far from the population mean: two stages leave a cone wide, the session goes on
    assert names == ["session_first.csv", "session_second.csv"] + [f"session_{k}.csv" for k in range(3, len(names) + 1)]
    assert len(names) >= 3 and all(sf.root.joinpath(f"model_{k}.json").is_file() for k in range(2, len(names)))
    assert all(s["present"] for s in sf.stages())
    assert demo.run.completed and demo.run.fault == 0


def test_the_demo_acquires_a_designed_pattern_inside_the_envelopes(demo):
    """make demo acquires what a patient would get (docs/safety.md H6): the population-safe first
    pattern inside the population envelope, each later one inside the envelope of the patients the
    fit before it allows."""
    sf = demo.folder
    sessions = sf.session_files()
    heads = [[c for c in read_session(p).comments if c.startswith("envelope: ")] for p in sessions]
    assert heads[0] and heads[0][0].startswith("envelope: population") and "left foot" in heads[0][0]
    # each later one: every patient the last fit's estimate allows (its design's prior points)
    fits = ["model_first.json"] + [f"model_{k}.json" for k in range(2, len(sessions))]
    for head, fit in zip(heads[1:], fits, strict=True):
        assert head and head[0].startswith("envelope: population") and f"the estimate of {fit} times the anatomy prior" in head[0]
    for p in sessions:
        pattern = p.with_name(p.name.replace("session", "pattern"))
        assert "99.9 % safe established" in pattern.read_text(), pattern


def test_sim_workflow_identifies_the_hidden_axes(demo):
    model = PatientModel.load(demo.folder.path("model"))
    truth = PatientModel(*DEMO_AXES, side=DEMO_SIDE)
    assert model.side == DEMO_SIDE
    for got, want, ci in ((model.ttj_axis(), truth.ttj_axis(), model.ttj_ci95_deg),
                          (model.stj_axis(), truth.stj_axis(), model.stj_ci95_deg)):
        err = axis_angle_between_deg(got, want)
        assert err < max(1.5, ci), (err, ci)


def test_sim_workflow_records_provenance(demo):
    d = json.loads(demo.folder.path("model").read_text())
    assert d["patient_id"] == "DEMO-001"
    assert d["side"] == "left"
    assert d["rig_id"] == "sim"
    assert d["software_version"].startswith("ankle-ocp ")
    assert datetime.date.fromisoformat(d["date"]) <= datetime.date.today()          # an ISO date, not in the future
    session = demo.folder.load_session()
    assert any(c.startswith("rig_id: sim") for c in session.comments)


def test_sim_workflow_plans_the_shortened_default_protocol(demo):
    proto = demo.folder.load_protocol()
    default = Protocol.load(None)
    assert [e.kind for e in proto.exercises] == [e.kind for e in default.exercises]
    assert all(e.reps == 1 for e in proto.exercises)
    text = demo.folder.path("protocol").read_text()
    assert "shortened for the demo" in text
    plan = demo.folder.load_plan()
    log = demo.folder.load_run_log()
    assert len(log) >= len(plan)
    assert log.fault.max() == 0


def test_demo_refuses_a_non_empty_folder_without_force(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("the clinician's notes\n")
    rc, out, err = run_cli(["demo", "--out", tmp_path], capsys)
    assert rc == 2
    assert str(tmp_path) in err and "--force" in err
    assert len(err.strip().splitlines()) == 1
    assert (tmp_path / "notes.txt").read_text() == "the clinician's notes\n"


def test_force_replaces_only_our_files(tmp_path):
    (tmp_path / "notes.txt").write_text("keep me\n")
    (tmp_path / "run_log.csv").write_text("stale\n")
    (tmp_path / "model.json").write_text("{}\n")
    sf = prepare_folder(tmp_path, force=True)
    assert not sf.has("run_log") and not sf.has("model")
    assert (tmp_path / "notes.txt").read_text() == "keep me\n"


def test_demo_rejects_a_file_as_folder(tmp_path, capsys):
    f = tmp_path / "x"
    f.write_text("")
    rc, _, err = run_cli(["demo", "--out", f], capsys)
    assert rc == 2 and str(f) in err


def test_rig_axes_mirror_a_left_foot():
    assert rig_axes((14, 72, 35, 28), "right") == pytest.approx((14, 72, 35, 28))
    assert rig_axes((14, 72, 35, 28), "left") == pytest.approx((14, -72, 35, -28))


@pytest.mark.timeout(120)
def test_emulator_workflow_short_protocol(emulator_built, tmp_path):
    """The same workflow on the real firmware under simavr (real time, ~30 s)."""
    proto = Protocol(0.0, Rom(20, 50, 35, 15),
                     (Exercise("dfpf", 1, reps=1, max_speed_dps=20, df_deg=10, pf_deg=10),), "test")
    res = run_demo(tmp_path / "emu", rig="emulator", pattern="grid:10:3", protocol=proto, quiet=True)
    sf = res.folder
    assert all(s["present"] for s in sf.stages())
    assert res.run.completed and res.run.fault == 0
    assert res.run.backend.startswith("emulator")
    model = PatientModel.load(sf.path("model"))
    truth = PatientModel(*DEMO_AXES, side=DEMO_SIDE)
    assert axis_angle_between_deg(model.ttj_axis(), truth.ttj_axis()) < max(2.0, model.ttj_ci95_deg)
    assert axis_angle_between_deg(model.stj_axis(), truth.stj_axis()) < max(2.0, model.stj_ci95_deg)
    assert json.loads(sf.path("model").read_text())["rig_id"] == "emulator"
    html = sf.path("report").read_text()
    assert "emulator" in html and "Not run yet" not in html


def test_a_fault_during_the_run_is_logged_and_reported(demo, tmp_path):
    """The patient presses the stop button mid-run: the run stops (exit 3) and the report shows the fault."""
    import shutil

    from hil.executor import RunAborted
    from hil.sim_rig import SimRig
    from ankle_ocp.app.report import build_report
    from ankle_ocp.app.workflow import Reporter, stage_run

    shutil.copytree(demo.folder.root, tmp_path / "f")
    sf = SessionFolder(tmp_path / "f")
    (sf.path("run_log")).unlink()
    rig = SimRig(sim_axes=DEMO_AXES, side=DEMO_SIDE, realtime=False)
    rig.at(4.0, lambda r: r.set_button(True))
    with pytest.raises(RunAborted):
        stage_run(sf, rig, Reporter(quiet=True), side=DEMO_SIDE, rig_id="sim")
    log = sf.load_run_log()
    assert log.fault.max() > 0
    html = build_report(sf)
    assert "reported faults" in html and "stop_button" in html
    assert "plan covered" in html


def test_demo_continuous_acquires_telemetry_and_identifies_from_it(tmp_path, capsys):
    """``demo --continuous``: the pattern swept for --duration-s, every telemetry row recorded, the
    model identified from the continuous session (lag estimated), then plan, run and report."""
    out = tmp_path / "session"
    proto = Protocol(0.0, Rom(20, 50, 35, 15),
                     (Exercise("dfpf", 1, reps=1, max_speed_dps=20, df_deg=10, pf_deg=10),), "test")
    res = run_demo(out, rig="sim", short=True, quiet=True, continuous_s=20.0, protocol=proto)
    doc = json.loads(res.folder.path("model").read_text())
    acq = doc["fit"]["acquisition"]
    assert acq["mode"] == "continuous" and acq["rows_recorded"] > 1500 and acq["lag_estimated"]
    model, truth = PatientModel.load(res.folder.path("model")), PatientModel(*DEMO_AXES, side=DEMO_SIDE)
    assert axis_angle_between_deg(model.ttj_axis(), truth.ttj_axis()) < max(3 * model.ttj_ci95_deg, 0.3)
    assert axis_angle_between_deg(model.stj_axis(), truth.stj_axis()) < max(3 * model.stj_ci95_deg, 0.3)
    assert res.run.completed and res.folder.has("report")
    rc, _, err = run_cli(["demo", "--out", tmp_path / "x", "--duration-s", "10"], capsys)
    assert rc == 2 and "--continuous" in err


def test_sim_workflow_model_matches_the_published_schema(demo):
    d = json.loads(demo.folder.path("model").read_text())
    assert schema_errors(d) == [] and d["frame"]["mirrored"] == (d["side"] == "left")
