"""The record through the pipeline, as the command line (and the console) reach it: ``run --patient``
refuses, before the rig opens, a forged summary, another patient's plan, a model older than the
patient's latest (unless named) and a plan wider than a ROM narrowed in the record (docs/safety.md
H3, H5), and guards the run with the record's ROM; a registration that fails after the run keeps
the log for ``db import``; the clinic's day on the twin. SQLite and PostgreSQL."""
from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import pytest

from ankle_ocp.app.record import store as store_mod
from ankle_ocp.formats.runlog import read_run_log
from ankle_ocp.model import PatientModel, model_hash
from ankle_ocp.rom import Rom
from hil import rig as rigs
from tests.app.record.conftest import make_visit
from tests.app.record.test_guard import _replan, second_visit
from tests.conftest import run_cli

PID = "DEMO-001"
#: the demo's hidden patient (its left foot), so that its plans run on the twin as they were made for it
DEMO_FOOT = ["--sim-axes", "14,72,35,28", "--side", "left"]
TWIN = ["--rig", "sim", "--sim-fast", "--home", "--confirm"]


@pytest.fixture
def db(db_url, monkeypatch, tmp_path):
    monkeypatch.setenv("ANKLE_OCP_STORE", str(tmp_path / "state" / "store"))
    return ["--db", db_url]


@pytest.fixture
def opened(monkeypatch):
    """Every rig the command opens (through the one factory), the twin all the same."""
    made, real = [], rigs.open_rig

    def counting(*a, **kw):
        made.append(a)
        return real(*a, **kw)
    monkeypatch.setattr(rigs, "open_rig", counting)
    return made


def _run(plan, capsys, db, *more):
    return run_cli(["run", plan, *TWIN, *DEMO_FOOT, "--patient", PID, *more, *db], capsys)


def _refused(rc, err, opened, log: Path, *words):
    said = [ln for ln in err.strip().splitlines() if ln.startswith("ankle-ocp run:")]
    assert rc == 2 and len(said) == 1 and "Traceback" not in err, err
    assert all(w in said[0] for w in words), said[0]
    assert opened == [] and not log.exists()                    # before the rig opened, nothing logged


def test_run_refuses_a_forged_summary_before_the_rig_opens(visit, db, opened, tmp_path, capsys):
    summary = visit / "plan.summary.json"
    d = json.loads(summary.read_text())
    d["rom_deg"] = {"df": 30, "pf": 60, "inv": 45, "ev": 25}     # widened by hand; samples and hash untouched
    summary.write_text(json.dumps(d))
    log = tmp_path / "log.csv"
    rc, out, err = _run(visit / "plan.csv", capsys, db, "--log", log)
    _refused(rc, err, opened, log, "plan.summary.json's ROM DF 30 deg is wider than patient DEMO-001's current ROM "
                                   "in the record (DF 20 deg", "nothing was moved")
    rc, out, err = run_cli(["run", visit / "plan.csv", *TWIN, *DEMO_FOOT, "--log", log], capsys)
    assert rc == 0 and opened, err                              # without the record the summary is believed


def test_run_refuses_a_forged_summary_registered_by_the_plans_own_joint_angles(rec, demo, db, opened, tmp_path,
                                                                                 capsys):
    rec.add_patient(PID, "left", rom=Rom(12, 30, 20, 10))
    v = make_visit(demo.folder.root, tmp_path / "v", 1)
    summary = v / "plan.summary.json"
    d = json.loads(summary.read_text())
    d["rom_deg"] = {"df": 12, "pf": 30, "inv": 20, "ev": 10}     # narrowed to the record's before registration
    summary.write_text(json.dumps(d))
    rec.register_session_folder(PID, v)
    log = tmp_path / "log.csv"
    rc, out, err = _run(v / "plan.csv", capsys, db, "--log", log)
    _refused(rc, err, opened, log, "the plan reaches DF 15.00 deg", "beyond patient DEMO-001's current ROM in the "
                                                                     "record (DF 12 deg)")


def test_run_refuses_another_patients_plan_before_the_rig_opens(rec, visit, demo, db, opened, tmp_path, capsys):
    rec.add_patient("P0002", "left", rom=Rom(20, 50, 35, 15))
    other = make_visit(demo.folder.root, tmp_path / "other", 1, patient_id="P0002")
    _replan(other, capsys, dfpf_df_deg=12)
    rec.register_session_folder("P0002", other)
    log = tmp_path / "log.csv"
    rc, out, err = _run(other / "plan.csv", capsys, db, "--log", log)
    _refused(rc, err, opened, log, "this plan was made for patient P0002, not for DEMO-001: nothing was moved")
    rc, out, err = _run(other / "plan.csv", capsys, db, "--log", log, "--model", other / "model.json")
    _refused(rc, err, opened, log, "made for patient P0002")
    loose = make_visit(demo.folder.root, tmp_path / "loose", 7)
    _replan(loose, capsys, dfpf_df_deg=11)                        # planned, never registered
    rc, out, err = _run(loose / "plan.csv", capsys, db, "--log", log)
    _refused(rc, err, opened, log, "this plan is not in the record for patient DEMO-001")


def test_run_refuses_an_older_models_plan_unless_named_then_guards_it_with_the_records_rom(rec, visit, demo, db,
                                                                                          opened, tmp_path, capsys):
    second_visit(rec, demo, tmp_path, capsys)                     # the patient's axes identified again
    log = tmp_path / "log.csv"
    rc, out, err = _run(visit / "plan.csv", capsys, db, "--log", log)
    _refused(rc, err, opened, log, "is not patient DEMO-001's latest accepted one (model.json of visit 2)",
             "name the older model with --model")
    rec.record_rom(PID, Rom(22, 52, 36, 16))                      # measured a little wider today
    rc, out, err = _run(visit / "plan.csv", capsys, db, "--log", log, "--model", visit / "model.json")
    assert rc == 0 and len(opened) == 1, err
    assert "patient DEMO-001: visit 1: registered run_log.csv (version 2)" in out
    lg = read_run_log(log)
    assert any(c.startswith("envelope: model") and "ROM DF 22 / PF 52 / INV 36 / EV 16 deg" in c for c in lg.comments)
    assert any("patient: DEMO-001; ROM 22,52,36,16 deg" in c for c in lg.comments)
    v = rec.visits(PID)[0]
    assert v.runs == 2 and v.outcomes == ("completed", "completed") and rec.check().ok


def test_run_refuses_a_plan_wider_than_a_rom_narrowed_in_the_record_then_plan_patient_replans(visit, db, opened,
                                                                                              tmp_path, capsys):
    rc, out, err = run_cli(["patient", "rom", PID, "15,30,20,10", *db], capsys)     # measured narrower today
    assert rc == 0, err
    log = tmp_path / "log.csv"
    rc, out, err = _run(visit / "plan.csv", capsys, db, "--log", log)
    _refused(rc, err, opened, log, "the plan's recorded ROM DF 20 deg is wider than patient DEMO-001's current ROM in "
                                   "the record (DF 15 deg", "re-plan with 'ankle-ocp plan --patient DEMO-001'")
    rc, out, err = run_cli(["plan", visit, "--patient", PID, "--force", "--quiet", *db], capsys)
    # the exercises lie inside 15/30/20/10 already, but the ends are nearer: the plan slows toward them sooner
    assert rc == 0 and "registered plan.csv (version 2), plan.summary.json (version 2), protocol.toml (version 2)" in out, err
    assert "exercise[2].inv_deg 20 deg" not in err and "exercise[3].pf_deg" not in err  # inside: left as written
    summary = json.loads((visit / "plan.summary.json").read_text())
    assert summary["rom_deg"] == {"df": 15, "pf": 30, "inv": 20, "ev": 10}
    assert "[rom_deg] is the patient's current ROM in the record" in (visit / "protocol.toml").read_text()
    rc, out, err = _run(visit / "plan.csv", capsys, db, "--log", log)
    assert rc == 0 and len(opened) == 1 and "registered run_log.csv (version 2)" in out, err


def test_a_run_whose_registration_fails_keeps_its_log_for_db_import(rec, visit, db, opened, monkeypatch, capsys):
    def full(fd, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(store_mod, "os_write", full)                 # the disk fills up during the run
    rc, out, err = _run(visit, capsys, db, "--force")
    said = [ln for ln in err.strip().splitlines() if ln.startswith("ankle-ocp run:")]
    assert rc == 3 and len(said) == 1 and "Traceback" not in err, err
    assert "the run not registered for patient DEMO-001" in said[0] and "No space left on device" in said[0]
    assert f"register them with: ankle-ocp db import {visit} --patient DEMO-001 --db" in said[0]
    lg = read_run_log(visit / "run_log.csv")
    assert any(c.startswith("complete:") for c in lg.comments) and lg.started is not None   # the run, whole
    assert rec.visits(PID)[0].runs == 1 and rec.check().ok and rec.check().unreferenced == 0
    monkeypatch.setattr(store_mod, "os_write", os.write)
    rc, out, err = run_cli(["db", "import", visit, "--patient", PID, *db], capsys)
    assert rc == 0 and "registered run_log.csv (version 2)" in out, err
    assert rec.visits(PID)[0].runs == 2


PROTOCOL = """rest_s = 1
[rom_deg]
df = 20
pf = 50
inv = 35
ev = 15
[[exercise]]
kind = "dfpf"
df_deg = 18
pf_deg = 20
reps = 2
max_speed_dps = 20
[[exercise]]
kind = "inev"
inv_deg = 15
ev_deg = 8
reps = 2
max_speed_dps = 15
"""


def test_the_clinics_day_on_the_twin(db, tmp_path, capsys):
    """patient add, home, session, plan, run and report with --patient; the ROM narrowed in the record,
    the run refused, re-planned and run again, the report made again; patient show, progress."""
    pid, day = "P0042", tmp_path / "2026-11-02"
    def ok(*args):
        rc, out, err = run_cli([*args, *db] if args[0] not in ("home",) else list(args), capsys)
        assert rc == 0, (args, err)
        return out, err
    out, _ = ok("patient", "add", pid, "--side", "right", "--rom", "16,32,21,11", "--notes", "ankle sprain")
    ok("home", "--rig", "sim", "--confirm")
    out, err = ok("session", *TWIN, "--patient", pid, "--out", day, "--duration-s", "30", "--no-refine")
    assert f"patient {pid}: new visit 1: registered model.json" in out
    assert "acquisitions inside ROM 16,32,21,11 deg (DF,PF,INV,EV), the record's" in out
    assert json.loads((day / "model.json").read_text())["patient_id"] == pid
    (tmp_path / "protocol.toml").write_text(PROTOCOL)
    out, err = ok("plan", day, "--protocol", tmp_path / "protocol.toml", "--patient", pid)
    assert "exercise[1].df_deg 18 deg is beyond the patient's ROM DF 16 deg: planned to 16 deg" in err
    assert f"patient {pid}: visit 1: registered plan.csv, plan.summary.json, protocol.toml" in out
    out, err = ok("run", day, *TWIN, "--patient", pid)
    assert f"patient {pid}: visit 1: registered run_log.csv" in out
    # every run refines the model: the run's log with the visit's sessions, accepted as the next model
    assert f"refined model {day / 'model_refined.json'}: accepted" in out, out
    assert f"patient {pid}: visit 1: registered model_refined.json" in out
    out, _ = ok("report", day, "--patient", pid)
    assert f"patient {pid}: visit 1: registered report.html" in out
    ok("patient", "rom", pid, "14,30,20,10")                       # measured narrower the next hour
    rc, out, err = run_cli(["run", day, *TWIN, "--patient", pid, "--force", *db], capsys)
    # the plan is of the session's model, older than the run's accepted refinement (and wider than the ROM)
    assert rc == 2 and "latest accepted one (model_refined.json of visit 1): re-plan from it" in err, err
    out, err = ok("plan", day, "--patient", pid, "--force")
    assert f"from {day / 'model_refined.json'}, the latest accepted model" in out + err
    assert "registered plan.csv (version 2)" in out and "protocol.toml (version 2)" in out
    assert json.loads((day / "plan.summary.json").read_text())["model_hash"] == model_hash(
        PatientModel.load(day / "model_refined.json"))
    out, err = ok("run", day, *TWIN, "--patient", pid, "--force")
    assert "registered run_log.csv (version 2)" in out
    out, _ = ok("report", day, "--patient", pid, "--force")
    assert "registered report.html (version 2)" in out
    out, _ = ok("patient", "show", pid)
    assert "current ROM: DF 14 / PF 30 / INV 20 / EV 10 deg" in out and "completed, completed" in out
    assert "visit 1: report.html version 2 (latest)" in out and "visit 1: report.html version 1," in out
    page = tmp_path / "progress.html"
    out, _ = ok("progress", pid, "--out", page)
    assert page.is_file() and "1 visit(s) of patient P0042" in out
    out, _ = ok("db", "check")
    assert "record ok" in out
