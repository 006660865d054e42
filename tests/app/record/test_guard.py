"""The record guards the patient (docs/safety.md H3, H5): ``guard_run`` refuses a plan made for another
patient, for a model that is not the patient's latest accepted one (unless named), or beyond the
patient's current ROM in the record, whatever the plan's summary says."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from ankle_ocp.errors import BadInput
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from tests.app.record.conftest import make_visit
from tests.conftest import run_cli

PID = "DEMO-001"


def _replan(folder: Path, capsys, **changes) -> None:
    """Plan the folder's model again with its protocol changed (``dfpf_df_deg=12``: the first exercise's df_deg)."""
    text = (folder / "protocol.toml").read_text()
    for key, value in changes.items():
        kind, field = key.split("_", 1)
        head = f'kind = "{kind}"'
        i = text.index(head)
        j = text.index(field, i)
        k = text.index("\n", j)
        text = text[:j] + f"{field} = {value}" + text[k:]
    (folder / "protocol.toml").write_text(text)
    rc, out, err = run_cli(["plan", folder, "--force", "--quiet"], capsys)
    assert rc == 0, err


def test_a_plan_of_this_patient_inside_the_record_rom_is_allowed_with_the_records_rom(rec, visit):
    g = rec.guard_run(PID, visit / "plan.csv", PatientModel.load(visit / "model.json"))
    assert g.rom == Rom(20, 50, 35, 15) and g.model.name == "model.json" and g.model.visit == 1


def test_a_plan_made_for_another_patient_is_refused(rec, visit, demo, tmp_path, capsys):
    rec.add_patient("P0002", "left", rom=Rom(20, 50, 35, 15))
    other = make_visit(demo.folder.root, tmp_path / "other", 1, patient_id="P0002")
    _replan(other, capsys, dfpf_df_deg=12)
    rec.register_session_folder("P0002", other)
    model = PatientModel.load(other / "model.json")
    with pytest.raises(BadInput, match=f"made for patient P0002, not for {PID}: nothing was moved"):
        rec.guard_run(PID, other / "plan.csv", model)
    loose = make_visit(demo.folder.root, tmp_path / "loose", 9)
    _replan(loose, capsys, dfpf_df_deg=11)
    with pytest.raises(BadInput, match=f"not in the record for patient {PID}"):
        rec.guard_run(PID, loose / "plan.csv", model)


def second_visit(rec, demo, tmp_path, capsys) -> Path:
    """Visit 2 of DEMO-001: the axes identified again (TTJ elevation +0.4 deg in every stage's fit, as
    other data would give), planned, registered."""
    v2 = make_visit(demo.folder.root, tmp_path / "v2", 2)
    for path in v2.glob("model*.json"):
        m = json.loads(path.read_text())
        m["ttj"]["theta_z_deg"] += 0.4
        path.write_text(json.dumps(m, indent=1))
    _replan(v2, capsys)
    rec.register_session_folder(PID, v2)
    return v2


def test_a_plan_for_an_older_model_is_refused_unless_the_model_is_named(rec, visit, demo, tmp_path, capsys):
    v2 = second_visit(rec, demo, tmp_path, capsys)
    old = PatientModel.load(visit / "model.json")
    with pytest.raises(BadInput, match=r"is not patient DEMO-001's latest accepted one \(model.json of visit 2\)"):
        rec.guard_run(PID, visit / "plan.csv", old)
    g = rec.guard_run(PID, visit / "plan.csv", old, model_named=True)
    assert g.model.visit == 1
    assert rec.guard_run(PID, v2 / "plan.csv", PatientModel.load(v2 / "model.json")).model.visit == 2
    with pytest.raises(BadInput, match="made for another model than the one given"):
        rec.guard_run(PID, visit / "plan.csv", PatientModel.load(v2 / "model.json"))
    stranger = json.loads((visit / "model.json").read_text())
    stranger["stj"]["phi_y_deg"] += 3
    p = tmp_path / "stranger.json"
    p.write_text(json.dumps(stranger))
    with pytest.raises(BadInput, match="made for another model"):
        rec.guard_run(PID, visit / "plan.csv", PatientModel.load(p), model_named=True)


def test_a_plan_wider_than_the_records_rom_is_refused_whatever_its_summary_says(rec, visit):
    model = PatientModel.load(visit / "model.json")
    rec.record_rom(PID, Rom(15, 30, 20, 10))               # narrower than the protocol's 20/50/35/15
    with pytest.raises(BadInput, match=r"the plan's recorded ROM DF 20 deg is wider than patient DEMO-001's current "
                                       r"ROM in the record \(DF 15 deg"):
        rec.guard_run(PID, visit / "plan.csv", model)
    summary = visit / "plan.summary.json"
    d = json.loads(summary.read_text())
    d["rom_deg"] = {"df": 15, "pf": 30, "inv": 20, "ev": 10}   # the summary forged to agree with the record
    summary.write_text(json.dumps(d))
    with pytest.raises(BadInput, match="the plan's recorded ROM DF 20 deg is wider"):
        rec.guard_run(PID, visit / "plan.csv", model)


def test_a_forged_summary_registered_is_still_judged_by_the_plans_joint_angles(rec, demo, tmp_path):
    """The summary's ROM forged narrow before registration: the record believes it, but the plan's
    own joint angles (DF 15 deg) are compared with the record's ROM (DF 12 deg)."""
    rec.add_patient(PID, "left", rom=Rom(12, 30, 20, 10))
    v = make_visit(demo.folder.root, tmp_path / "v", 1)
    summary = v / "plan.summary.json"
    d = json.loads(summary.read_text())
    d["rom_deg"] = {"df": 12, "pf": 30, "inv": 20, "ev": 10}
    summary.write_text(json.dumps(d))
    rec.register_session_folder(PID, v)
    with pytest.raises(BadInput, match=r"the plan reaches DF 15.00 deg at t = .* beyond patient DEMO-001's current ROM "
                                       r"in the record \(DF 12 deg\)"):
        rec.guard_run(PID, v / "plan.csv", PatientModel.load(v / "model.json"))


def test_no_rom_in_the_record_is_refused(rec, demo, tmp_path):
    rec.add_patient(PID, "left")
    v = make_visit(demo.folder.root, tmp_path / "v", 1)
    rec.register_session_folder(PID, v)
    with pytest.raises(BadInput, match="has no ROM in the record"):
        rec.guard_run(PID, v / "plan.csv", PatientModel.load(v / "model.json"))
