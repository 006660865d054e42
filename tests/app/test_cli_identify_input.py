"""Every kind of bad input to simulate/identify/export-urdf: exit 2 and one line naming where."""
import json

import pytest

from tests.conftest import run_cli

GOOD = "psi_deg,theta_deg,phi_deg\n-10,-10,-8.74\n-10,10,10.66\n10,-10,-8.97\n10,10,11.75\n5,0,0.14\n"


def _identify(tmp_path, capsys, text, *extra, name="s.csv"):
    p = tmp_path / name
    p.write_text(text)
    return run_cli(["identify", p, "--out", tmp_path / "m.json", *extra], capsys)


def _one_line(err: str) -> str:
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("text,expect", [
    ("psi_deg,theta_deg\n1,2\n", "missing required column 'phi_deg'"),
    ("psi_deg,theta_dg,phi_deg\n1,2,3\n", "did you mean 'theta_deg'"),
    ("psi_deg,theta_deg,phi_deg\n1,2,abc\n", "line 2, column phi_deg: expected a number, found 'abc'"),
    ("psi_deg,theta_deg,phi_deg\n1,nan,3\n", "line 2, column theta_deg: expected a finite number"),
    ("psi_deg,theta_deg,phi_deg\n1,2,inf\n", "expected a finite number"),
    ("", "empty file"),
    ("# only a comment\n", "empty file"),
    ("psi_deg,theta_deg,phi_deg\n", "no samples"),
    ("psi_deg,psi_deg,phi_deg\n1,2,3\n", "appears twice"),
    (GOOD + "psi_deg,theta_deg,phi_deg\n1,2,3\n", "line 7: the header row is repeated"),
    ("psi_deg,theta_deg,phi_deg\n1,2,3\n572.9,2,3\n", "line 3, column psi_deg: 572.9 deg is outside the rig's mechanical range"),
    ("psi_deg,theta_deg,phi_deg\n1,2\n", "expected 3 cells"),
    ("psi_deg,theta_deg,phi_deg,px_mm,py_mm\n1,2,3,4,5\n", "missing pz_mm"),
    ("psi_deg,theta_deg,phi_deg,px_mm,py_mm,pz_mm\n1,2,3,0,0,0\n2,3,4,,,\n", "filled on 1 of 2 rows only"),
    ("psi_deg,theta_deg,phi_deg,px_mm,py_mm,pz_mm\n1,2,3,0,,0\n", "all given or all empty"),
])
def test_bad_session_files(tmp_path, capsys, text, expect):
    rc, out, err = _identify(tmp_path, capsys, text)
    assert rc == 2
    line = _one_line(err)
    assert "s.csv" in line and expect in line, line
    assert not (tmp_path / "m.json").exists()


def test_missing_session_file(tmp_path, capsys):
    rc, out, err = run_cli(["identify", tmp_path / "nope.csv", "--out", tmp_path / "m.json"], capsys)
    assert rc == 2 and "no such file" in _one_line(err)


def test_d_mm_smaller_than_data_allow(tmp_path, capsys):
    sess = tmp_path / "s.csv"
    rc, _, err = run_cli(["simulate", "--axes", "10,79,42,22", "--positions", "--encoders", "exact", "--out", sess], capsys)
    assert rc == 0, err
    rc, out, err = run_cli(["identify", sess, "--out", tmp_path / "m.json", "--d-mm", "40", "--encoders", "exact"], capsys)
    assert rc == 2
    line = _one_line(err)
    assert "--d-mm 40 is smaller than the data allow" in line and "infeasible" in line


@pytest.mark.parametrize("bad", ["0", "-5", "abc"])
def test_d_mm_not_positive(tmp_path, capsys, bad):
    rc, out, err = _identify(tmp_path, capsys, GOOD, "--d-mm", bad)
    assert rc == 2 and "--d-mm" in err and "Traceback" not in err


def test_existing_output_not_overwritten(tmp_path, capsys):
    (tmp_path / "m.json").write_text("precious")
    rc, out, err = _identify(tmp_path, capsys, GOOD)
    assert rc == 2 and "--force" in _one_line(err)
    assert (tmp_path / "m.json").read_text() == "precious"


@pytest.mark.parametrize("doc,expect", [
    ({"schema": "ankle-ocp/model/0", "ttj": {}, "stj": {}}, "schema is 'ankle-ocp/model/0'"),
    ({"schema": "ankle-ocp/model/1", "ttj": {"theta_z_deg": 10}, "stj": {"phi_z_deg": 1, "phi_y_deg": 2}}, "field ttj.theta_y"),
    ({"schema": "ankle-ocp/model/1", "ttj": {"theta_z_deg": 10, "theta_y_deg": "x"}, "stj": {"phi_z_deg": 1, "phi_y_deg": 2}}, "expected a finite number"),
    ({"schema": "ankle-ocp/model/1", "side": "middle", "ttj": {}, "stj": {}}, "field side"),
    ([1, 2], "expected a JSON object"),
])
def test_bad_model_json(tmp_path, capsys, doc, expect):
    p = tmp_path / "m.json"
    p.write_text(json.dumps(doc))
    rc, out, err = run_cli(["export-urdf", p, "--out", tmp_path / "m.urdf"], capsys)
    assert rc == 2
    line = _one_line(err)
    assert "m.json" in line and expect in line, line


def test_model_not_json(tmp_path, capsys):
    p = tmp_path / "m.json"
    p.write_text("{not json")
    rc, out, err = run_cli(["export-urdf", p, "--out", tmp_path / "m.urdf"], capsys)
    assert rc == 2 and "not valid JSON" in _one_line(err)


@pytest.mark.parametrize("axes,expect", [("10,79,42", "four comma-separated"), ("10,79,42,x", "phi_y"), ("100,79,42,22", "theta_z")])
def test_simulate_bad_axes(tmp_path, capsys, axes, expect):
    rc, out, err = run_cli(["simulate", "--axes", axes, "--out", tmp_path / "s.csv"], capsys)
    assert rc == 2 and expect in _one_line(err)


@pytest.mark.parametrize("pattern", ["grid:20", "grid:x:5", "grid:90:5", "spiral"])
def test_simulate_bad_pattern(tmp_path, capsys, pattern):
    rc, out, err = run_cli(["simulate", "--axes", "10,79,42,22", "--pattern", pattern, "--out", tmp_path / "s.csv"], capsys)
    assert rc == 2 and "--pattern" in _one_line(err)
