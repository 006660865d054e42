"""Bad inputs to 'ankle-ocp plan': exit 2 with one line naming the field; unreachable exercises: exit 3."""
from __future__ import annotations

import json


import pytest

from ankle_ocp.app.cli import main
from ankle_ocp.model import PatientModel
from ankle_ocp.limits import RigLimits
from ankle_ocp.formats.plan import read_plan

BASE = """rest_s = 2
[rom_deg]
df = 20
pf = 50
inv = 35
ev = 15
"""
DFPF = """[[exercise]]
kind = "dfpf"
df_deg = 10
pf_deg = 20
reps = 2
max_speed_dps = 20
"""


@pytest.fixture()
def model(tmp_path):
    p = tmp_path / "model.json"
    PatientModel(10, 79, 42, 22).save(p)
    return p


def run(tmp_path, model, protocol_text, *extra, rig_text=None):
    proto = tmp_path / "protocol.toml"
    proto.write_text(protocol_text)
    args = ["plan", str(model), "--protocol", str(proto), "--out", str(tmp_path / "plan.csv"), "--quiet", "--force"]
    if rig_text is not None:
        (tmp_path / "rig.toml").write_text(rig_text)
        args += ["--rig-config", str(tmp_path / "rig.toml")]
    return main(args + list(extra))


def one_line(capsys):
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("text, field", [
    (BASE + DFPF.replace("pf_deg = 20", "pf_deg = 60"), "exercise[1].pf_deg: 60 exceeds rom_deg.pf = 50"),
    (BASE + DFPF.replace('"dfpf"', '"toeraise"'), "exercise[1].kind"),
    (BASE + DFPF.replace("reps = 2", "reps = 2\nspeed = 3"), "exercise[1].speed"),
    (BASE + DFPF.replace("reps = 2", "reps = 0"), "exercise[1].reps"),
    (BASE + DFPF.replace("max_speed_dps = 20", "max_speed_dps = -5"), "exercise[1].max_speed_dps"),
    (BASE + DFPF.replace("reps = 2", "reps = 2\ninv_deg = 5"), "exercise[1].inv_deg"),
    (BASE + DFPF + DFPF.replace("df_deg = 10", "df_deg = 25"), "exercise[2].df_deg: 25 exceeds rom_deg.df = 20"),
    (BASE.replace("pf = 50", "pf = 0") + DFPF, "rom_deg.pf"),
    (BASE, "exercise"),
    (BASE + DFPF.replace("reps = 2", "reps = 2\nperiod_s = 1.5"), "exercise[1].period_s"),
    ("rest_s = 2\n" + DFPF, "rom_deg"),
    (BASE + "colour = 3\n" + DFPF, "colour"),
    ("rest_s = [\n", "not valid TOML"),
])
def test_bad_protocol_exit_2(tmp_path, model, capsys, text, field):
    assert run(tmp_path, model, text) == 2
    err = one_line(capsys)
    assert field in err and "protocol.toml" in err


def test_unknown_kind_lists_valid(tmp_path, model, capsys):
    assert run(tmp_path, model, BASE + DFPF.replace('"dfpf"', '"toeraise"')) == 2
    err = one_line(capsys)
    assert "dfpf" in err and "inev" in err and "circumduction" in err


def test_period_too_short_gives_minimum(tmp_path, model, capsys):
    assert run(tmp_path, model, BASE + DFPF.replace("reps = 2", "reps = 2\nperiod_s = 2")) == 2
    err = one_line(capsys)
    assert "exercise[1].period_s" in err and "minimum feasible" in err


def test_bad_rig_exit_2(tmp_path, model, capsys):
    assert run(tmp_path, model, BASE + DFPF, rig_text="[gimbal]\nmax_jerk_dps3 = [300, 0]\n") == 2
    assert "gimbal.max_jerk_dps3[1]" in one_line(capsys)


def test_model_schema_exit_2(tmp_path, model, capsys):
    d = json.loads(model.read_text())
    d["schema"] = "ankle-ocp/model/2"
    model.write_text(json.dumps(d))
    assert run(tmp_path, model, BASE + DFPF) == 2
    assert "schema" in one_line(capsys)


def test_no_overwrite_without_force(tmp_path, model, capsys):
    (tmp_path / "protocol.toml").write_text(BASE + DFPF)
    (tmp_path / "plan.csv").write_text("x\n")
    rc = main(["plan", str(model), "--protocol", str(tmp_path / "protocol.toml"), "--out", str(tmp_path / "plan.csv"), "--quiet"])
    assert rc == 2 and "--force" in one_line(capsys)
    assert (tmp_path / "plan.csv").read_text() == "x\n"


def test_unreachable_exit_3(tmp_path, model, capsys):
    # a rig with a narrow outer gimbal range cannot reach 20° plantarflexion
    rc = run(tmp_path, model, BASE + DFPF, rig_text="[gimbal]\nrange_deg = [[-12, 12], [-35, 35]]\n")
    assert rc == 3
    err = one_line(capsys)
    assert "exercise[1]" in err and "beyond its range" in err and "by " in err


def test_straight_line_plan_with_other_rig(tmp_path, model):
    rc = run(tmp_path, model, BASE + DFPF, rig_text="[gimbal]\nmax_velocity_dps = [15, 20]\ncontrol_rate_hz = 50\n")
    assert rc == 0
    lim = RigLimits(max_velocity_dps=(15, 20), control_rate_hz=50)
    plan = read_plan(tmp_path / "plan.csv", lim)
    assert plan.dt == pytest.approx(0.02)


@pytest.mark.parametrize("content, where", [
    ("t_s,psi_deg\n0,0\n", "missing column"),
    ("t_s,psi_deg,theta_deg,phi_deg,alpha_deg,beta_deg,segment\n0,0,0,0,0,0,rest\n0.01,x,0,0,0,0,rest\n", "row 3, column psi_deg"),
    ("t_s,psi_deg,theta_deg,phi_deg,alpha_deg,beta_deg,segment\n0,0,0,0,0,0,rest\n0.01,0,0,0,0,0,rest\n0.03,0,0,0,0,0,rest\n", "evenly"),
    ("t_s,psi_deg,theta_deg,phi_deg,alpha_deg,beta_deg,segment\n0,0,0,0,0,0,rest\n0.01,1,0,0,0,0,rest\n", "neutral"),
])
def test_read_plan_rejects_malformed(tmp_path, content, where):
    from ankle_ocp.errors import BadInput
    p = tmp_path / "bad.csv"
    p.write_text(content)
    with pytest.raises(BadInput, match=where):
        read_plan(p)


def test_rig_toml_is_rig_config_and_the_old_spelling_gets_a_hint(tmp_path, model, capsys):
    proto = tmp_path / "protocol.toml"
    proto.write_text(BASE + DFPF)
    rc = main(["plan", str(model), "--protocol", str(proto), "--rig", str(tmp_path / "rig.toml"),
               "--out", str(tmp_path / "plan.csv"), "--quiet"])
    err = one_line(capsys)
    assert rc == 2 and f"--rig-config {tmp_path / 'rig.toml'}" in err and "back-end" in err
    assert not (tmp_path / "plan.csv").exists()
