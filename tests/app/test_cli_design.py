"""ankle-ocp design: a good run writes a pattern acquire can read; bad input exits 2 naming the field."""
import numpy as np
import pytest

from ankle_ocp.formats.pattern import parse_pattern
from tests.conftest import run_cli


def test_design_cli_writes_pattern(tmp_path, capsys):
    out = tmp_path / "pattern.csv"
    rc, so, se = run_cli(["design", "--duration-s", "15", "--prior", "nominal", "--no-refine", "--out", out], capsys)
    assert rc == 0, se
    P = parse_pattern(str(out))
    assert len(P) >= 6 and np.all(np.abs(P) <= 35)
    header = [l for l in out.read_text().splitlines() if not l.startswith("#")][0]
    assert header.split(",") == ["psi_deg", "theta_deg", "t_s"]
    assert "predicted axis error" in so
    # the ROM is checked at the poses and along the moves between them, and both are reported
    import re

    m = re.search(r"along the path between the poses \(every prior point\): ([0-9.]+) deg", so)
    assert m and float(m.group(1)) <= 0.05, so
    assert re.search(r"along the path between them [0-9.]+ deg for every prior point", out.read_text())
    # the first stage's population rule: shown on fresh patients, with its bound, in the output and the header
    m = re.search(r"unsafe fraction at most ([0-9.]+) % \(95 % Clopper-Pearson upper bound\): 99.9 % safe established", so)
    assert m and float(m.group(1)) <= 0.1, so
    assert "population safety along the path" in out.read_text()


@pytest.mark.parametrize("args,field", [
    (["--rom", "20,40,30"], "--rom"),
    (["--rom", "20,abc,30,15"], "--rom: PF"),
    (["--rom", "20,40,-30,15"], "--rom: INV"),
    (["--duration-s", "0"], "--duration-s"),
    (["--duration-s", "-5"], "--duration-s"),
    (["--duration-s", "0.5"], "--duration-s"),
    (["--settle-s", "-1"], "--settle-s"),
])
def test_design_cli_bad_input(tmp_path, capsys, args, field):
    rc, so, se = run_cli(["design", *args, "--prior", "nominal", "--no-refine", "--out", tmp_path / "p.csv"], capsys)
    assert rc == 2, (rc, se)
    lines = [l for l in se.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and "Traceback" not in se and field in lines[0], se


def test_design_cli_bad_rig_file(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    rig.write_text("[gimbal]\nmax_velocity_dps = [0, 30]\n")
    rc, so, se = run_cli(["design", "--rig-config", rig, "--out", tmp_path / "p.csv"], capsys)
    assert rc == 2 and "max_velocity_dps" in se
    # --rig is the back-end in every command: the old spelling of RIG.toml is refused with a hint
    rc, so, se = run_cli(["design", "--rig", rig, "--out", tmp_path / "p.csv"], capsys)
    lines = se.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and f"--rig-config {rig}" in lines[0] and "back-end" in lines[0], se
    assert not (tmp_path / "p.csv").exists()


def test_design_cli_records_the_rest_model(tmp_path, capsys):
    """Default: acquire's outward approach (edge-outward, δ marginalised); --rest-model uniform on request;
    the model is in the pattern header and the edge model's bound is the smaller one."""
    import re

    out = {}
    for name, extra in (("edge", []), ("uniform", ["--rest-model", "uniform"])):
        path = tmp_path / f"{name}.csv"
        # --rom-on nominal: the rest model's effect on the bound, without the population rule's small poses
        rc, so, se = run_cli(["design", "--duration-s", "15", "--prior", "nominal", "--no-refine", "--one-shot",
                              "--rom-on", "nominal", *extra, "--out", path], capsys)
        assert rc == 0, se
        head = [l for l in path.read_text().splitlines() if l.startswith("#")]
        out[name] = (head, [float(v) for v in re.search(r"TTJ ([0-9.]+) deg, STJ ([0-9.]+) deg", so).groups()])
    assert any("rest_model=edge-outward" in l and "marginalised" in l for l in out["edge"][0])
    assert any("rest_model=uniform" in l for l in out["uniform"][0])
    assert out["edge"][1][0] < out["uniform"][1][0] and out["edge"][1][1] < out["uniform"][1][1]
    rc, so, se = run_cli(["design", "--rest-spread-counts", "0", "--out", tmp_path / "x.csv"], capsys)
    assert rc == 2 and "--rest-spread-counts" in se


def test_second_design_for_a_foot_that_cannot_follow_the_paper_pattern(tmp_path, capsys):
    """A first model whose foot cannot reach the paper pattern's (5, 10) (STJ φz 56°, φy 36°, a
    patient 1.4 sd from the anatomy mean): the second design is made and written; the comparison
    with the paper pattern says it is not reachable (it stopped the whole session before)."""
    from ankle_ocp.model import PatientModel
    model = tmp_path / "first.json"
    cov = np.diag([0.37, 0.09, 0.57, 3.06])
    PatientModel(11.61, 73.64, 56.14, 35.76, ttj_ci95_deg=1.31, stj_ci95_deg=2.40,
                 extra={"covariance_axes_deg2": cov.tolist()}).save(model)
    out = tmp_path / "second.csv"
    rc, stdout, err = run_cli(["design", "--model", model, "--duration-s", "10", "--no-refine", "--out", out], capsys)
    assert rc == 0, err
    assert "the paper pattern is not reachable for these axes" in stdout and out.exists()
    assert "99.9 % safe established" in out.read_text()
