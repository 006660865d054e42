"""export-osim: an OpenSim 4 model (two PinJoints) and .mot motions, checked with the stdlib XML parser.

The heel marker is placed by composing the file's own frames the way OpenSim defines them (offset
frames: translation, then a body-fixed x-y-z rotation; a PinJoint turns about the common Z) and
compared with the project's kinematics; with the ``opensim`` package installed, OpenSim itself too.
"""
import importlib.util
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from ankle_ocp import kinematics as kin
from ankle_ocp.formats.plan import Plan, write_plan
from ankle_ocp.formats.runlog import RunLogWriter
from ankle_ocp.model import Positions, PatientModel
from tests.conftest import run_cli

POSITIONS = Positions((3.0, 70.0, -4.0), (5.0, -28.0, 6.0), (-2.0, -44.0, 3.0), 75.0)


def vec(el, tag):
    return np.array([float(x) for x in el.find(tag).text.split()])


def offset(frame):
    a, b, c = vec(frame, "orientation")
    X = np.eye(4)
    X[:3, :3] = kin.rot_x(a) @ kin.rot_y(b) @ kin.rot_z(c)
    X[:3, 3] = vec(frame, "translation")
    return X


def osim_heel(root, q_rad):
    """Heel marker (mm) and calcaneus rotation in ground at coordinates ``q_rad``, from the XML alone."""
    X = {"ground": np.eye(4)}
    for joint, q in zip(root.iter("PinJoint"), q_rad):
        parent, child = (joint.find(s).text.removesuffix("_offset") for s in ("socket_parent_frame", "socket_child_frame"))
        frames = {f.get("name"): f for f in joint.iter("PhysicalOffsetFrame")}
        Rq = np.eye(4)
        Rq[:3, :3] = kin.rot_z(q)
        X[child] = X[parent] @ offset(frames[f"{parent}_offset"]) @ Rq @ np.linalg.inv(offset(frames[f"{child}_offset"]))
    marker = root.find(".//Marker")
    assert marker.find("socket_parent_frame").text == "/bodyset/calcaneus"
    p = X["calcaneus"] @ np.append(vec(marker, "location"), 1.0)
    return p[:3] * 1000.0, X["calcaneus"][:3, :3]


@pytest.mark.parametrize("side", ["right", "left"])
def test_osim_places_the_heel_as_the_project_does(tmp_path, capsys, side, rng):
    model = PatientModel(12.0, 75.0, 38.0, 26.0, side=side, positions=POSITIONS)
    model.save(tmp_path / "m.json")
    rc, out, err = run_cli(["export-osim", tmp_path / "m.json", "--out", tmp_path / "m.osim", "--rom", "18,44,31,12"],
                           capsys)
    assert rc == 0 and err == "", err
    root = ET.parse(tmp_path / "m.osim").getroot()
    assert root.tag == "OpenSimDocument" and root.get("Version") == "40000"
    s = "r" if side == "right" else "l"
    coords = [c for c in root.iter("Coordinate")]
    assert [c.get("name") for c in coords] == [f"ankle_angle_{s}", f"subtalar_angle_{s}"]
    assert np.degrees(vec(coords[0], "range")) == pytest.approx([-44, 18])     # -PF .. DF
    assert np.degrees(vec(coords[1], "range")) == pytest.approx([-12, 31])     # -EV .. INV
    assert [b.get("name") for b in root.iter("Body")] == ["talus", "calcaneus"]
    assert sum(float(b.find("mass").text) for b in root.iter("Body")) == pytest.approx(0.0137 * 73 * 1.01)
    s_df, s_inv = model.clinical_signs()
    for df, inv in [(0, 0), (10, 0), (0, 10), (-30, -8)] + [tuple(rng.uniform(-40, 30, 2)) for _ in range(6)]:
        P, R = osim_heel(root, np.radians([df, inv]))
        a, b = np.radians([s_df * df, s_inv * inv])
        assert np.abs(P - model.heel_position(a, b)).max() < 1e-8
        assert np.abs(R - model.foot_rotation(a, b)).max() < 1e-9
    # the coordinates mean what their names say: dorsiflexion raises the toes, inversion turns the sole medially
    R = osim_heel(root, np.radians([10, 0]))[1]
    assert (R @ [0.1, 0, 0])[1] > 0.01
    R = osim_heel(root, np.radians([0, 10]))[1]
    assert (R @ [0, -1.0, 0])[2] * (-1 if side == "right" else 1) > 0.1
    text = (tmp_path / "m.osim").read_text()
    assert "Wu et al. 2002" in text and f"a {side} foot" in text and "de Leva" in text
    if importlib.util.find_spec("opensim") is not None:   # the optional extra: OpenSim's own reading
        # in a process of its own: opensim's wheel bundles another CasADi, which clashes with this one
        script = ("import math, sys, opensim\n"
                  "m = opensim.Model(sys.argv[1]); st = m.initSystem()\n"
                  "m.getCoordinateSet().get(0).setValue(st, math.radians(10)); m.realizePosition(st)\n"
                  "loc = m.getMarkerSet().get('heel').getLocationInGround(st)\n"
                  "print(*(loc.get(i) * 1000 for i in range(3)))\n")
        proc = subprocess.run([sys.executable, "-c", script, str(tmp_path / "m.osim")], capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        heel = [float(v) for v in proc.stdout.split()[-3:]]
        assert np.allclose(heel, model.heel_position(np.radians(10 * s_df), 0), atol=1e-8)


def smooth_joint_path(n=201, dt=0.01):
    t = np.arange(n) * dt
    w = np.sin(np.pi * np.clip(t - 0.1, 0, t[-1] - 0.2) / (t[-1] - 0.2)) ** 2   # at rest for 0.1 s at both ends
    return t, np.column_stack([14 * w, -9 * w * np.cos(2 * np.pi * t / t[-1])])


def test_mot_of_a_plan_and_of_a_run_log(tmp_path, capsys):
    model = PatientModel(10.0, 79.0, 42.0, 22.0, side="left", positions=POSITIONS)
    folder = tmp_path / "session"
    model.save(folder / "model.json")
    t, joint = smooth_joint_path()
    gimbal = np.array([np.degrees(kin.zxy_angles(model.foot_rotation(*np.radians(q)))) for q in joint])
    write_plan(Plan(t, gimbal, joint, ["dfpf 1"] * len(t), 0.01), folder / "plan.csv")
    with RunLogWriter(folder / "run_log.csv", clock=lambda: 0.0) as log:
        for k in range(len(t)):
            log.row({"t_s": t[k], "psi_cmd_deg": gimbal[k, 0], "theta_cmd_deg": gimbal[k, 1], "psi_deg": gimbal[k, 0],
                     "theta_deg": gimbal[k, 1], "phi_deg": gimbal[k, 2], "fault": 0})
    rc, out, err = run_cli(["export-osim", folder, "--out", tmp_path / "osim" / "ankle.osim"], capsys)
    assert rc == 0, err
    s_df, s_inv = model.clinical_signs()
    for name, tol in (("plan.mot", 1e-6), ("run_log.mot", 1e-4)):   # the log writes 5 decimals
        lines = (tmp_path / "osim" / name).read_text().splitlines()
        k = lines.index("endheader")
        assert "version=1" in lines[:k] and f"nRows={len(t)}" in lines[:k] and "inDegrees=yes" in lines[:k]
        assert lines[k + 1].split("\t") == ["time", "ankle_angle_l", "subtalar_angle_l"]
        data = np.array([[float(x) for x in ln.split("\t")] for ln in lines[k + 2:]])
        assert np.allclose(data[:, 0], t)
        # the run log's measured gimbal angles, solved through the chain, give back the plan's joint angles
        assert np.abs(data[:, 1:] - joint * [s_df, s_inv]).max() < tol
    rc, _, err = run_cli(["export-osim", folder, "--out", tmp_path / "osim" / "ankle.osim"], capsys)
    assert rc == 2 and "--force" in err


def test_osim_refuses_to_replace_a_recorded_run_log(tmp_path, capsys):
    model = PatientModel(10.0, 79.0, 42.0, 22.0)
    model.save(tmp_path / "m.json")
    (tmp_path / "x.osim").write_text("t_s,psi_cmd_deg,theta_cmd_deg,psi_deg,theta_deg,phi_deg,fault\n0,0,0,0,0,0,0\n")
    rc, _, err = run_cli(["export-osim", tmp_path / "m.json", "--out", tmp_path / "x.osim", "--force"], capsys)
    assert rc == 2 and "run log" in err
    assert "no identified hinge points" not in err     # the refusal comes first, alone
