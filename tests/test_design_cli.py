"""ankle-ocp design: a good run writes a pattern acquire can read; bad input exits 2 naming the field."""
import numpy as np
import pytest

from hil.patterns import parse_pattern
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
    rc, so, se = run_cli(["design", "--rig", rig, "--out", tmp_path / "p.csv"], capsys)
    assert rc == 2 and "max_velocity_dps" in se
