"""A therapy run's refinement in the record: the patient's next model only when its verdict is
'accepted'; one the data disagree with is kept, flagged in the progress report and never the
latest accepted model (docs/safety.md H45). SQLite and PostgreSQL."""
from __future__ import annotations

from dataclasses import replace

from ankle_ocp.app.record.progress import build_progress
from ankle_ocp.model import PatientModel, model_hash

PID = "DEMO-001"


def _refinement(src, dest, verdict: str, shift_deg: float):
    """The visit's model as a run's refinement with ``verdict`` (its axes moved a little, so it is a model of its own)."""
    m = PatientModel.load(src)
    r = replace(m, theta_z_deg=m.theta_z_deg + shift_deg, extra=dict(m.extra))
    r.extra["refinement"] = {"verdict": verdict, "accepted": verdict == "accepted", "disagrees": verdict == "disagrees",
                             "previous_model_hash": model_hash(m)}
    r.save(dest)
    return dest


def test_only_an_accepted_refinement_becomes_the_patients_model_and_a_disagreeing_one_is_flagged(rec, visit):
    session_model = rec.latest_model(PID)
    plan_id = rec.guard_run(PID, visit / "plan.csv", PatientModel.load(visit / "model.json")).plan_id
    bad = _refinement(visit / "model.json", visit / "model_refined.json", "disagrees", 3.0)
    reg = rec.register_refinement(PID, plan_id, bad)
    assert reg.visit == 1 and "model_refined.json" in reg.added
    assert rec.latest_model(PID).model_hash == session_model.model_hash           # kept, not used
    assert rec.visits(PID)[0].refinements == ("disagrees",)
    page = build_progress(rec.patient(PID), rec.visits(PID), "test")
    assert "disagrees: flagged, not used" in page
    good = _refinement(visit / "model.json", visit / "model_refined.json", "accepted", 0.05)
    reg = rec.register_refinement(PID, plan_id, good)
    assert reg.versions["model_refined.json"] == 2
    latest = rec.latest_model(PID)
    assert latest.name == "model_refined.json" and latest.model_hash == model_hash(PatientModel.load(good))
    v = rec.visits(PID)[0]
    assert v.refinements == ("disagrees", "accepted") and v.model.model_hash == latest.model_hash
    assert "accepted" in build_progress(rec.patient(PID), rec.visits(PID), "test")
    # the folder, read again (report, db import), accepts the plan of the model the refinement refined
    assert rec.register_session_folder(PID, visit).visit == 1


def test_a_session_with_a_patient_is_registered_with_every_stage(db_url, tmp_path, monkeypatch, capsys):
    from ankle_ocp.app.record import open_record
    from tests.conftest import run_cli

    monkeypatch.setenv("ANKLE_OCP_STORE", str(tmp_path / "state" / "store"))
    db = ["--db", db_url]
    rc, out, err = run_cli(["patient", "add", "P7", "--side", "left", "--rom", "20,50,35,15", *db], capsys)
    assert rc == 0, err
    day = tmp_path / "day"
    rc, out, err = run_cli(["session", "--rig", "sim", "--sim-fast", "--home", "--confirm", "--sim-axes",
                            "14,72,35,28", "--patient", "P7", "--out", day, *db], capsys)
    assert rc == 0, err
    assert "target reached" in out and (day / "session_3.csv").is_file()
    rec = open_record(db_url, store=str(tmp_path / "state" / "store"))
    try:
        reg = rec.register_session_folder("P7", day)        # all there already: the session registered every stage
        assert reg.visit == 1 and not reg.added
        assert {"session_3.csv", "pattern_3.csv", "model_2.json", "model.json"} <= set(reg.already)
        assert rec.latest_model("P7").name == "model.json"
        assert rec.visits("P7")[0].acquisitions == len(list(day.glob("session_*.csv")))
    finally:
        rec.close()
