"""Issue #18, bad input: every input that used to crash or be accepted gives exit 2 and one line
naming the file and the row/field; data that parses but cannot be right gives exit 3 naming the
likely cause; --force never replaces an input or a file of another kind."""
from __future__ import annotations

import numpy as np
import pytest

from ankle_ocp.errors import BadInput
from ankle_ocp.formats.pattern import read_pattern_csv
from ankle_ocp.formats.session import read_session
from ankle_ocp.limits import RigLimits
from tests.conftest import run_cli
from trajectories.protocol import Protocol


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def session_text(tmp_path_factory):
    d = tmp_path_factory.mktemp("s")
    from ankle_ocp.app.cli import main
    assert main(["simulate", "--axes", "10,79,42,22", "--out", str(d / "s.csv")]) == 0
    return (d / "s.csv").read_text()


def _rows(text):
    return [ln for ln in text.splitlines() if ln and not ln.startswith("#")]


def test_counts_instead_of_degrees_refused_exit_3(session_text, tmp_path, capsys):
    rows = _rows(session_text)
    out = ["# converted to counts", rows[0]]
    for ln in rows[1:]:
        p, t, f = (float(x) for x in ln.split(","))
        out.append(f"{round(p * 4)},{round(t * 4)},{f:.4f}")        # gimbals in counts (1440/rev)
    (tmp_path / "c.csv").write_text("\n".join(out) + "\n")
    rc, _, err = run_cli(["identify", tmp_path / "c.csv", "--out", tmp_path / "m.json"], capsys)
    line = one_line(err)
    assert rc == 3 and "c.csv" in line and "counts" in line and not (tmp_path / "m.json").exists()


def test_swapped_columns_refused_exit_3(session_text, tmp_path, capsys):
    (tmp_path / "w.csv").write_text(session_text.replace("psi_deg,theta_deg,phi_deg", "theta_deg,psi_deg,phi_deg"))
    rc, _, err = run_cli(["identify", tmp_path / "w.csv", "--out", tmp_path / "m.json"], capsys)
    line = one_line(err)
    assert rc == 3 and "swapped" in line and "w.csv" in line and not (tmp_path / "m.json").exists()
    rc, _, err = run_cli(["identify", tmp_path / "w.csv", "--out", tmp_path / "m.json", "--accept-implausible"], capsys)
    assert rc == 0 and "WARNING" in err and "far outside the literature" in err


def test_good_session_no_warning(session_text, tmp_path, capsys):
    (tmp_path / "s.csv").write_text(session_text)
    rc, _, err = run_cli(["identify", tmp_path / "s.csv", "--out", tmp_path / "m.json"], capsys)
    assert rc == 0 and err == ""


def test_incomplete_sessions_warn(session_text, tmp_path, capsys):
    body = [ln for ln in session_text.splitlines() if not ln.startswith("# complete")]
    (tmp_path / "k.csv").write_text("\n".join(body) + "\n")                          # killed: no marker
    rc, _, err = run_cli(["identify", tmp_path / "k.csv", "--out", tmp_path / "m.json"], capsys)
    assert rc == 0 and "warning" in err and "cut off" in err
    keep = body[:-8] + ["# stopped after 8 of 16 samples: interrupted (Ctrl-C)", "# complete: 8 samples"]
    (tmp_path / "st.csv").write_text("\n".join(keep) + "\n")
    rc, _, err = run_cli(["identify", tmp_path / "st.csv", "--out", tmp_path / "m2.json"], capsys)
    assert rc == 0 and "stopped early" in err and "8 of 16" in err
    part = "\n".join(body) + "\n2.750000,-8.25000"                                     # cut mid-row
    (tmp_path / "p.csv").write_text(part)
    s = read_session(tmp_path / "p.csv")
    assert s.n == 16 and s.warnings and "partial" in s.warnings[0]
    rc, _, err = run_cli(["identify", tmp_path / "p.csv", "--out", tmp_path / "m3.json"], capsys)
    assert rc == 0 and "partial last row" in err


def test_cut_off_acquisition_with_too_few_samples_exit_2(session_text, tmp_path, capsys):
    rows = _rows(session_text)
    text = "# acquired by ankle-ocp acquire on sim\n" + "\n".join(rows[:4]) + "\n"   # killed after 3 samples
    (tmp_path / "f.csv").write_text(text)
    rc, _, err = run_cli(["identify", tmp_path / "f.csv", "--out", tmp_path / "m.json"], capsys)
    assert rc == 2 and "only 3 sample(s)" in one_line(err)


PROTO = """rest_s = 1
[rom_deg]
df = 20
pf = 40
inv = 30
ev = 15
[[exercise]]
kind = "dfpf"
df_deg = 10
pf_deg = 10
reps = {reps}
max_speed_dps = {speed}
hold_s = {hold}
"""


@pytest.mark.parametrize("kw,field", [
    ({"reps": 100000000}, "exercise[1].reps"), ({"hold": "1e7"}, "exercise[1].hold_s"),
    ({"speed": "1e-9"}, "exercise[1].max_speed_dps"), ({"reps": 900, "hold": 20}, "exercise[1].reps"),
    ({"speed": "1e6"}, "exercise[1].max_speed_dps"),
])
def test_protocol_bounded(tmp_path, kw, field):
    args = {"reps": 2, "speed": 20, "hold": 0, **kw}
    with pytest.raises(BadInput, match=field.replace("[", r"\[").replace("]", r"\]")):
        Protocol.from_dict(__import__("tomllib").loads(PROTO.format(**args)), source="p.toml")


def test_protocol_rom_500_refused():
    import tomllib
    d = tomllib.loads(PROTO.format(reps=1, speed=20, hold=0).replace("pf = 40", "pf = 500"))
    with pytest.raises(BadInput, match=r"rom_deg\.pf"):
        Protocol.from_dict(d, source="p.toml")


@pytest.mark.parametrize("line,field", [
    ("range_deg = [[-1e6, 1e6], [-35, 35]]", "gimbal.range_deg[0]"),
    ("max_velocity_dps = [1000, 30]", "gimbal.max_velocity_dps[0]"),
    ("max_acceleration_dps2 = [60, 1e5]", "gimbal.max_acceleration_dps2[1]"),
    ("max_jerk_dps3 = 1e9", "gimbal.max_jerk_dps3[0]"),
    ("control_rate_hz = 0.01", "gimbal.control_rate_hz"),
    ("control_rate_hz = 1000", "gimbal.control_rate_hz"),
])
def test_rig_toml_bounded(tmp_path, line, field):
    p = tmp_path / "rig.toml"
    p.write_text(f"[gimbal]\n{line}\n")
    with pytest.raises(BadInput) as e:
        RigLimits.load(p)
    assert field in str(e.value) and "rig.toml" in str(e.value)


@pytest.mark.parametrize("rom", ["1,1,1,1", "3,3,3,3"])
def test_design_tiny_rom_exit_2(tmp_path, capsys, rom):
    rc, _, err = run_cli(["design", "--rom", rom, "--out", tmp_path / "d.csv"], capsys)
    assert rc == 2 and "--rom" in one_line(err)


def test_tracking_limit_bounded(tmp_path, capsys):
    rc, _, err = run_cli(["run", tmp_path / "p.csv", "--rig", "sim", "--log", tmp_path / "l.csv",
                          "--tracking-limit-deg", "1e9"], capsys)
    assert rc == 2 and "--tracking-limit-deg" in err and "off" in err


@pytest.mark.parametrize("content,words", [
    ("psi_deg,theta_deg\n5,5\n".encode("utf-16"), "UTF-16"),
    ("# pose caf\u00e9\npsi_deg,theta_deg\n5,5\n".encode("latin-1"), "not UTF-8"),
    (b"\xef\xbb\xbfpsi_deg,theta_deg\n5,5\n", None),
    (b"psi_deg;theta_deg;phi_deg\n5;5;0\n", "separated by ';'"),
    (None, "directory"),
])
def test_pattern_csv_encodings(tmp_path, content, words):
    p = tmp_path / "pat.csv"
    if content is None:
        p.mkdir()
    else:
        p.write_bytes(content)
    if words is None:
        assert read_pattern_csv(p).tolist() == [[5.0, 5.0]]          # a UTF-8 BOM is fine
        return
    with pytest.raises(BadInput) as e:
        read_pattern_csv(p)
    assert words in str(e.value) and "pat.csv" in str(e.value)


def test_session_semicolons_named(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text("psi_deg;theta_deg;phi_deg\n1;2;3\n")
    with pytest.raises(BadInput, match="separated by ';'"):
        read_session(p)


def test_force_never_replaces_an_input_or_another_kind(session_text, plan_files, tmp_path, capsys):  # noqa: F811
    s = tmp_path / "s.csv"
    s.write_text(session_text)
    rc, _, err = run_cli(["identify", s, "--out", s, "--force"], capsys)
    assert rc == 2 and "input" in one_line(err) and s.read_text() == session_text
    rc, _, _ = run_cli(["identify", s, "--out", tmp_path / "m.json"], capsys)
    assert rc == 0
    model = (tmp_path / "m.json").read_text()
    rc, _, err = run_cli(["export-urdf", tmp_path / "m.json", "--out", tmp_path / "m.json", "--force"], capsys)
    assert rc == 2 and "input" in one_line(err) and (tmp_path / "m.json").read_text() == model
    other = tmp_path / "other.json"
    other.write_text(model)
    rc, _, err = run_cli(["export-urdf", tmp_path / "m.json", "--out", other, "--force"], capsys)
    assert rc == 2 and "model JSON" in one_line(err) and other.read_text() == model
    rc, _, err = run_cli(["simulate", "--axes", "10,79,42,22", "--out", tmp_path / "m.json", "--force"], capsys)
    assert rc == 2 and "model JSON" in one_line(err)
    rc, _, err = run_cli(["run", plan_files[0], "--rig", "sim", "--log", s, "--force"], capsys)
    assert rc == 2 and "session (recorded data" in one_line(err) and s.read_text() == session_text
    rc, _, err = run_cli(["run", plan_files[0], "--rig", "sim", "--log", plan_files[0], "--force"], capsys)
    assert rc == 2 and "input" in one_line(err)
    rc, _, _ = run_cli(["identify", s, "--out", tmp_path / "m.json", "--force"], capsys)   # same kind: fine
    assert rc == 0


def test_run_log_partial_last_row_skipped_with_a_warning(tmp_path):
    from ankle_ocp.formats.runlog import RunLogWriter, read_run_log
    w = RunLogWriter(tmp_path / "l.csv", ["test"])
    for k in range(3):
        w.row({"t_s": k * 0.01, "psi_cmd_deg": 0.0, "theta_cmd_deg": 0.0, "psi_deg": 0.0, "theta_deg": 0.0,
               "phi_deg": 0.0, "fault": 0})
    w.close()
    text = (tmp_path / "l.csv").read_text()
    assert text.splitlines()[-1] == "# complete: 3 rows"
    (tmp_path / "c.csv").write_text(text.replace("# complete: 3 rows\n", "") + "0.0300,0.0,0.0")
    lg = read_run_log(tmp_path / "c.csv")
    assert len(lg) == 3 and lg.warnings and "partial" in lg.warnings[0]
