"""``ankle-ocp report FOLDER``: a self-contained HTML report rendered from a real session folder.

The folder is produced by a short workflow on the simulated rig (simulated clock, a few seconds).
"""
from __future__ import annotations

import base64
import html as htmllib
import json

import numpy as np
import re
import shutil

import pytest

from ankle_ocp.anatomy import REFERENCES, clinical_angles
from ankle_ocp.errors import BadInput
from ankle_ocp.model import PatientModel
from ankle_ocp.app.report import build_report, write_report
from ankle_ocp.app.session_folder import SessionFolder
from tests.conftest import run_cli

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def folder(demo):
    return demo.folder.root


@pytest.fixture(scope="module")
def report(folder):
    return (folder / "report.html").read_text(encoding="utf-8")


def text_of(html: str) -> str:
    """Visible text (tags stripped, entities decoded), whitespace collapsed."""
    t = re.sub(r"<style.*?</style>", " ", html, flags=re.S)
    t = re.sub(r"<[^>]+>", " ", t)
    return re.sub(r"\s+", " ", htmllib.unescape(t))


def test_sections_present(report):
    for sid in ("axes", "clinical", "fit", "plan", "run", "refs"):
        assert f'id="{sid}"' in report
    txt = text_of(report)
    for title in ("Identified axes", "The axes in clinical terms", "Fit quality and identifiability", "Therapy plan",
                  "Run on the rig", "References"):
        assert title in txt
    assert "Not run yet" not in txt
    assert "No faults" in txt


def test_images_embedded_as_png(report):
    imgs = re.findall(r'<img [^>]*src="([^"]+)"', report)
    assert len(imgs) >= 5  # axes, clinical, fit, plan, run
    for src in imgs:
        assert src.startswith("data:image/png;base64,")
        data = base64.b64decode(src.split(",", 1)[1])
        assert data.startswith(PNG) and len(data) > 10_000


def test_no_external_resources(report):
    assert not re.search(r"https?://|//[a-z0-9.-]+\.[a-z]{2,}/|\bwww\.", report, flags=re.I)
    assert "<script" not in report and "<link" not in report and "@import" not in report and "<iframe" not in report
    for attr in re.findall(r'\b(?:src|href)="([^"]*)"', report):
        assert attr.startswith("data:"), attr


def test_numbers_match_the_model_json(folder, report):
    d = json.loads((folder / "model.json").read_text())
    txt = text_of(report)
    for key, a, b in (("ttj", "theta_z_deg", "theta_y_deg"), ("stj", "phi_z_deg", "phi_y_deg")):
        for v in (d[key][a], d[key][b], d[key]["ci95_deg"], d[key]["sd_deg"]):
            assert f"{v:.2f}°" in txt, (key, v)
    assert f"{d['fit']['rms_residual']:.3f}°" in txt
    assert f"{d['fit']['residual_variance_ratio']:.2f}" in txt
    rows = sum(a["rows_recorded"] for a in d["fit"]["acquisitions"])      # the demo's session ends with a sweep
    files = " + ".join(p.name for p in SessionFolder(folder).session_files())
    assert files.startswith("session_first.csv + session_second.csv + session_3.csv")
    assert f"{d['fit']['n_samples']} of {rows} in {files}" in txt and d["fit"]["n_samples"] < rows
    for k in ("patient_id", "rig_id", "software_version", "date"):
        assert d[k] in txt
    model = PatientModel.from_dict(d)
    for ang in clinical_angles(model.ttj_axis(), model.stj_axis()):
        assert f"{ang.value_deg:.1f}°" in txt
        assert f"{ang.mean_deg:g}° ± {ang.sd_deg:g}°" in txt


def test_references_cited(report):
    txt = text_of(report)
    for ref in REFERENCES.values():
        assert ref in txt
    assert "[1]" in txt and "[2]" in txt


def test_plan_and_run_numbers(folder, report):
    summary = json.loads((folder / "plan.summary.json").read_text())
    txt = text_of(report)
    assert f"{summary['duration_s']:.1f} s" in txt
    for e in summary["exercises"]:
        assert e["label"] in txt
    assert "tracking error outer gimbal ψ" in txt and "RMS" in txt
    assert "plan covered" in txt and "100%" in txt


def test_the_run_section_gives_the_motor_currents_against_the_limit(folder, report):
    """The run log's currents and the session's limit: the peak in the text, the figure with it."""
    from ankle_ocp.formats.runlog import current_limit_a, read_run_log
    log = read_run_log(folder / "run_log.csv")
    cur = np.column_stack([log["current_psi_a"], log["current_theta_a"]])
    lim = current_limit_a(log.comments)
    assert lim == (0.8, 0.8) and 0.05 < np.nanmax(cur) < 0.8     # a free motion: under the limit, not nothing
    txt = text_of(report)
    pk = np.nanmax(cur, axis=0)
    assert f"Motor current: peak ψ {pk[0]:.2f} A, θ {pk[1]:.2f} A against the limits 0.80 / 0.80 A" in txt
    assert "motor current" in report                       # the figure's alt text: the current panel drawn


def test_report_command_refuses_to_overwrite(folder, capsys):
    rc, _, err = run_cli(["report", folder], capsys)
    assert rc == 2 and "report.html" in err and "--force" in err
    rc, out, _ = run_cli(["report", folder, "--force"], capsys)
    assert rc == 0 and "report.html" in out


def test_report_to_another_file(folder, tmp_path, capsys):
    out = tmp_path / "elsewhere.html"
    rc, _, _ = run_cli(["report", folder, "--out", out], capsys)
    assert rc == 0 and out.read_text().startswith("<!DOCTYPE html>")
    rc, _, err = run_cli(["report", folder, "--out", tmp_path / "r.pdf"], capsys)
    assert rc == 2 and "r.pdf" in err


def test_missing_stages_are_not_run_yet(folder, tmp_path):
    part = tmp_path / "partial"
    part.mkdir()
    for name in ("session_first.csv", "session_second.csv", "model.json"):     # the demo's designed session
        shutil.copy(folder / name, part / name)
    txt = text_of(build_report(part))
    assert txt.count("Not run yet") == 2  # plan and run
    assert "no plan.csv in this folder" in txt and "no run_log.csv in this folder" in txt
    assert "Identified axes" in txt
    (part / "model.json").unlink()
    txt = text_of(build_report(part))
    assert "no model.json in this folder" in txt
    assert "Acquisition" in txt


def test_run_log_without_samples(folder, tmp_path):
    part = tmp_path / "p"
    shutil.copytree(folder, part)
    (part / "run_log.csv").write_text("t_s,psi_cmd_deg,theta_cmd_deg,psi_deg,theta_deg,phi_deg,fault\n")
    txt = text_of(build_report(part))
    assert "no samples" in txt


def test_a_cut_off_run_log_is_said_in_the_report(folder, tmp_path):
    """A log cut off mid-row (power lost while writing) is read without its partial row, and the
    report says so instead of hiding what the reader skipped."""
    part = tmp_path / "cut"
    shutil.copytree(folder, part)
    text = (part / "run_log.csv").read_text()
    (part / "run_log.csv").write_text(text[:len(text) // 2].rsplit("\n", 1)[0] + "\n2.75,-8.2")
    txt = text_of(build_report(part))
    assert "run_log.csv: line" in txt and "partial last row" in txt


def test_faults_are_reported(folder, tmp_path):
    part = tmp_path / "f"
    shutil.copytree(folder, part)
    lines = (part / "run_log.csv").read_text().splitlines()
    header = [l for l in lines if not l.startswith("#")][0].split(",")
    fi = header.index("fault")
    out, k = [], 0
    for l in lines:
        if l.startswith("#") or l.startswith("t_s"):
            out.append(l)
            continue
        cells = l.split(",")
        k += 1
        if 300 <= k < 320:
            cells[fi] = "8"  # stall_psi
        out.append(",".join(cells))
    (part / "run_log.csv").write_text("\n".join(out) + "\n")
    txt = text_of(build_report(part))
    assert "reported faults" in txt and "stall_psi" in txt


@pytest.mark.parametrize("name, content, where", [
    ("model.json", "{not json", "model.json"),
    ("model.json", '{"schema": "ankle-ocp/model/1", "ttj": {}}', "model.json"),
    ("run_log.csv", "t_s,psi_cmd_deg,theta_cmd_deg,psi_deg,theta_deg,phi_deg,fault\n0,0,0,zero,0,0,0\n", "run_log.csv"),
    ("run_log.csv", "t_s,psi_cmd_deg,theta_deg\n0,0,0\n", "run_log.csv"),
    ("plan.csv", "t_s,psi_deg\n0,0\n", "plan.csv"),
    ("plan.summary.json", "[1, 2", "plan.summary.json"),
    ("protocol.toml", "rest_s = = 5", "protocol.toml"),
    ("session.csv", "psi_deg,theta_deg\n1,2\n", "session.csv"),
])
def test_malformed_file_is_bad_input_naming_it(folder, tmp_path, capsys, name, content, where):
    part = tmp_path / "bad"
    shutil.copytree(folder, part)
    (part / "report.html").unlink()
    (part / name).write_text(content)
    with pytest.raises(BadInput) as exc:
        build_report(part)
    assert where in str(exc.value)
    rc, _, err = run_cli(["report", part], capsys)
    assert rc == 2 and where in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (part / "report.html").exists()


def test_bad_folders(tmp_path, capsys):
    rc, _, err = run_cli(["report", tmp_path / "nope"], capsys)
    assert rc == 2 and "no such folder" in err
    rc, _, err = run_cli(["report", tmp_path], capsys)
    assert rc == 2 and "no session files" in err


def test_write_report_is_atomic_and_guarded(folder, tmp_path):
    part = tmp_path / "g"
    shutil.copytree(folder, part)
    before = (part / "report.html").read_bytes()
    with pytest.raises(BadInput):
        write_report(part)
    assert (part / "report.html").read_bytes() == before
    p = write_report(part, force=True)
    assert p == part / "report.html" and not (part / "report.html.tmp").exists()
