"""Patient records: provenance in the model, warnings when a model meets another foot or rig."""
from __future__ import annotations

import io
import json
import re

import pytest

from ankle_ocp.app.report import build_report
from ankle_ocp.app.session_folder import SessionFolder
from ankle_ocp.app.workflow import Reporter, stage_plan, stage_protocol
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """session.csv + model.json of a left foot identified on rig 'rig-A' (simulate + identify)."""
    import contextlib

    d = tmp_path_factory.mktemp("records")
    from ankle_ocp.app.cli import main
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["simulate", "--axes", "14,72,35,28", "--side", "left", "--out", str(d / "session.csv")]) == 0
        assert main(["identify", str(d / "session.csv"), "--side", "left", "--patient-id", "P-0042",
                     "--rig-id", "rig-A", "--out", str(d / "model.json")]) == 0
    return d


def _text(html: str) -> str:
    import html as h
    return re.sub(r"\s+", " ", h.unescape(re.sub(r"<[^>]+>", " ", html)))


def _reporter():
    from rich.console import Console
    buf = io.StringIO()
    return Reporter(console=Console(file=buf, width=200)), buf


def test_model_carries_the_record(folder):
    d = json.loads((folder / "model.json").read_text())
    assert (d["patient_id"], d["side"], d["rig_id"]) == ("P-0042", "left", "rig-A")
    assert d["software_version"].startswith("ankle-ocp ") and re.match(r"\d{4}-\d\d-\d\d$", d["date"])
    txt = _text(build_report(folder))
    for v in ("P-0042", "left foot", "rig-A", d["date"], d["software_version"]):
        assert v in txt


def test_report_warns_for_another_side_and_rig(folder, tmp_path):
    import shutil
    shutil.copy(folder / "model.json", tmp_path / "model.json")
    body = (folder / "session.csv").read_text()
    (tmp_path / "session.csv").write_text("# side: right\n# rig_id: rig-B\n" + body)
    (tmp_path / "run_log.csv").write_text("# rig_id: rig-C\nt_s,psi_cmd_deg,theta_cmd_deg,psi_deg,theta_deg,phi_deg,fault\n"
                                          "0,0,0,0,0,0,0\n0.01,0,0,0,0,0,0\n")
    txt = _text(build_report(tmp_path))
    assert "Warning:" in txt
    assert "identified for the left foot, but the right foot is in the rig" in txt
    assert "identified on rig 'rig-A', this is rig 'rig-B'" in txt
    assert "this is rig 'rig-C'" in txt


def test_no_warning_when_side_and_rig_match(folder, tmp_path):
    import shutil
    shutil.copy(folder / "model.json", tmp_path / "model.json")
    (tmp_path / "session.csv").write_text("# side: left\n# rig_id: rig-A\n" + (folder / "session.csv").read_text())
    assert "Warning:" not in _text(build_report(tmp_path))


def test_plan_stage_warns_when_the_model_is_for_another_foot_or_rig(folder, tmp_path):
    import shutil
    shutil.copy(folder / "model.json", tmp_path / "model.json")
    sf = SessionFolder(tmp_path)
    rep, buf = _reporter()
    from ankle_ocp.rom import Rom
    from trajectories.protocol import Exercise, Protocol
    proto = Protocol(0.0, Rom(20, 50, 35, 15), (Exercise("dfpf", 1, reps=1, max_speed_dps=20, df_deg=5, pf_deg=5),), "t")
    stage_protocol(sf, rep, short=True, protocol=proto)
    stage_plan(sf, rep, side="right", rig_id="rig-B")
    out = buf.getvalue()
    assert "warning: plan: model was identified for the left foot, but the right foot is in the rig" in out
    assert "rig 'rig-A', this is rig 'rig-B'" in out
    assert sf.has("plan") and sf.has("plan_summary")
    rep, buf = _reporter()
    stage_plan(sf, rep, side="left", rig_id="rig-A")
    assert "warning" not in buf.getvalue()


def test_identify_does_not_overwrite_a_record(folder, capsys):
    before = (folder / "model.json").read_text()
    rc, _, err = run_cli(["identify", folder / "session.csv", "--out", folder / "model.json"], capsys)
    assert rc == 2 and "--force" in err
    assert (folder / "model.json").read_text() == before


def test_run_warns_for_the_other_foot(tmp_path, capsys):
    """`run --side` with a model identified for the other foot warns before moving."""
    from ankle_ocp.app.cli import main
    from ankle_ocp.model import PatientModel

    model = tmp_path / "m.json"
    PatientModel(12.0, 75.0, 38.0, 26.0, side="left").save(model)
    proto = tmp_path / "p.toml"
    proto.write_text('rest_s = 0.5\n[rom_deg]\ndf = 20\npf = 40\ninv = 30\nev = 15\n'
                     '[[exercise]]\nkind = "dfpf"\ndf_deg = 3\npf_deg = 3\nreps = 1\nmax_speed_dps = 20\n')
    plan = tmp_path / "plan.csv"
    assert main(["plan", str(model), "--protocol", str(proto), "--out", str(plan), "--quiet"]) == 0
    rc = main(["run", str(plan), "--rig", "sim", "--home", "--confirm", "--sim-fast", "--model", str(model), "--side", "right",
               "--log", str(tmp_path / "log.csv")])
    err = capsys.readouterr().err
    assert rc == 0 and "identified for the left foot" in err
