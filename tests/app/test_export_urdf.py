"""export-urdf: the patient's chain, ROM and frame, read back by pinocchio and urdfdom's check_urdf."""
import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from ankle_ocp import kinematics as kin, pinocchio_model as pm
from ankle_ocp.model import DEFAULT_POSITIONS, Positions, PatientModel
from tests.conftest import run_cli

POSITIONS = Positions((3.0, 70.0, -4.0), (5.0, -28.0, 6.0), (-2.0, -44.0, 3.0), 75.0)
CHECK_URDF = Path(sys.executable).with_name("check_urdf")  # urdfdom, installed with pinocchio (cmeel-urdfdom)


def export(tmp_path, capsys, model, *extra):
    model.save(tmp_path / "m.json")
    out = tmp_path / f"m-{len(list(tmp_path.iterdir()))}.urdf"
    rc, stdout, err = run_cli(["export-urdf", tmp_path / "m.json", "--out", out, *extra], capsys)
    assert rc == 0, err
    return out, err


@pytest.mark.parametrize("form", ["rpy", "axis"])
@pytest.mark.parametrize("side", ["right", "left"])
def test_heel_pose_matches_the_project_kinematics(tmp_path, capsys, form, side, rng):
    model = PatientModel(12.0, 75.0, 38.0, 26.0, side=side, positions=POSITIONS)
    out, err = export(tmp_path, capsys, model, "--form", form)
    assert "warning" not in err
    loaded = pm.load_urdf(out)
    assert loaded.nq == 2
    for a, b in [(0.0, 0.0), (0.3, -0.2), (-0.7, 0.5)] + [tuple(rng.uniform(-1, 1, 2)) for _ in range(10)]:
        R, P = pm.foot_pose(loaded, a, b)
        assert np.abs(R - model.foot_rotation(a, b)).max() < 1e-9
        assert np.abs(P - model.heel_position(a, b)).max() < 1e-8
    # the same masses as the independent pinocchio model: the inertias were rotated into each link frame
    built = pm.build_model(model)
    for q in ([0.0, 0.0], [0.4, -0.3]):
        Mu = pin.crba(loaded, loaded.createData(), np.array(q))
        Mb = pin.crba(built, built.createData(), np.array(q))
        assert np.allclose(Mu, Mb, rtol=1e-6, atol=1e-12)
    axes = [j.find("axis").get("xyz") for j in ET.parse(out).getroot().iter("joint") if j.get("type") == "revolute"]
    if form == "rpy":
        assert axes == ["0 0 1", "0 0 1"]
    else:   # the rig-frame axes: a left foot's are the JSON's (right-foot, mirrored) axes mirrored back
        d = json.loads((tmp_path / "m.json").read_text())
        for text, key in zip(axes, ("ttj", "stj")):
            assert np.allclose([float(x) for x in text.split()], kin.mirror_z(d[key]["axis"]) if side == "left"
                               else d[key]["axis"], atol=1e-9)


@pytest.mark.parametrize("side", ["right", "left"])
def test_joint_limits_are_the_patients_rom_with_the_sides_signs(tmp_path, capsys, side):
    model = PatientModel(10.0, 79.0, 42.0, 22.0, side=side, positions=DEFAULT_POSITIONS)
    out, _ = export(tmp_path, capsys, model, "--rom", "18,44,31,12")
    loaded = pm.load_urdf(out)
    toe, medial = np.array([100.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0 if side == "right" else 1.0])
    for k, (pos, neg) in enumerate([(18, 44), (31, 12)]):
        lo, hi = loaded.lowerPositionLimit[k], loaded.upperPositionLimit[k]
        assert sorted(np.degrees([abs(lo), abs(hi)])) == pytest.approx(sorted([pos, neg]))
        q = np.zeros(2)
        q[k] = hi
        R, _ = pm.foot_pose(loaded, *q)
        # the limit whose magnitude is DF (INV) is the one that raises the toes (turns the sole medially)
        up = (R @ toe)[1] > 0 if k == 0 else (R @ [0.0, -1.0, 0.0]) @ medial > 0
        assert np.degrees(hi) == pytest.approx(pos if up else neg)
    text = out.read_text()
    assert "Wu et al. 2002" in text and f"a {side} foot" in text and "ROM DF 18, PF 44, INV 31, EV 12" in text


def test_default_hinge_points_warn_in_the_file_and_on_stderr(tmp_path, capsys):
    out, err = export(tmp_path, capsys, PatientModel(10.0, 79.0, 42.0, 22.0))
    assert "no identified hinge points" in err
    assert "WARNING: no hinge points were identified" in out.read_text()
    assert np.allclose(pm.foot_pose(pm.load_urdf(out), 0.2, 0.1)[1],
                       PatientModel(10.0, 79.0, 42.0, 22.0).heel_position(0.2, 0.1), atol=1e-8)


@pytest.mark.parametrize("form", ["rpy", "axis"])
def test_check_urdf_accepts_both_forms(tmp_path, capsys, form):
    out, _ = export(tmp_path, capsys, PatientModel(10.0, 79.0, 42.0, 22.0, side="left", positions=POSITIONS),
                    "--form", form)
    res = subprocess.run([str(CHECK_URDF), str(out)], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "robot name is: ankle" in res.stdout and "child(1):  calcaneus" in res.stdout


def test_rom_from_the_session_folders_protocol(tmp_path, capsys):
    folder = tmp_path / "s"
    PatientModel(10.0, 79.0, 42.0, 22.0, positions=DEFAULT_POSITIONS).save(folder / "model.json")
    text = Path("trajectories/default_protocol.toml").read_text().replace("df = 20", "df = 17")
    (folder / "protocol.toml").write_text(text)
    rc, _, err = run_cli(["export-urdf", folder, "--out", tmp_path / "a.urdf"], capsys)
    assert rc == 0, err
    loaded = pm.load_urdf(tmp_path / "a.urdf")
    assert sorted(np.degrees([-loaded.lowerPositionLimit[0], loaded.upperPositionLimit[0]])) == pytest.approx([17, 50])
