"""The plan: about the true axes, within every limit and the ROM, at rest at neutral at both ends."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ankle_ocp.app.cli import main
from ankle_ocp.model import PatientModel
from ankle_ocp.checks import finite_differences
from ankle_ocp.limits import RigLimits
from ankle_ocp.formats.plan import read_plan, summary_path
from trajectories.protocol import Protocol

AXES = (12.0, 75.0, 38.0, 26.0)  # non-textbook axes
L = RigLimits()


def axis(z_deg, y_deg):  # eq. (1)/(2), written independently of ankle_ocp.kinematics
    z, y = math.radians(z_deg), math.radians(y_deg)
    return np.array([math.cos(z) * math.cos(y), math.sin(z), -math.cos(z) * math.sin(y)])


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    d = tmp_path_factory.mktemp("plan")
    PatientModel(*AXES).save(d / "model.json")
    out = d / "plan.csv"
    rc = main(["plan", str(d / "model.json"), "--protocol", "trajectories/default_protocol.toml",
               "--out", str(out), "--plot", str(d / "plan.png"), "--quiet"])
    assert rc == 0
    return d, read_plan(out), Protocol.load(None)


def off_axis_deg(plan, rows, u):
    R = Rotation.from_euler("ZXY", np.column_stack([plan.psi_deg, plan.theta_deg, plan.phi_deg])[rows], degrees=True)
    rv = R.as_rotvec()  # relative rotation from neutral (identity)
    perp = rv - np.outer(rv @ u, u)
    return np.degrees(np.linalg.norm(perp, axis=1))


def rows_of(plan, prefix):
    return np.array([s.startswith(prefix) for s in plan.segment])


def test_outputs_written(planned):
    d, plan, _ = planned
    assert (d / "plan.png").stat().st_size > 10_000
    s = json.loads(summary_path(d / "plan.csv").read_text())
    assert [e["label"] for e in s["exercises"]] == ["dfpf[1]", "inev[2]", "circumduction[3]"]
    assert 1.0 <= s["ratio_to_toppra"] <= 1.10
    assert "dfpf[1]:rep10" in plan.segment and "rest" in plan.segment and "dfpf[1]:move" in plan.segment


def test_dfpf_about_ttj_only(planned):
    _, plan, _ = planned
    rows = rows_of(plan, "dfpf[")
    assert np.all(plan.beta_deg[rows] == 0)
    assert np.max(np.abs(plan.alpha_deg[rows])) > 10
    assert off_axis_deg(plan, rows, axis(*AXES[:2])).max() < 0.01


def test_inev_about_stj_only(planned):
    _, plan, _ = planned
    rows = rows_of(plan, "inev[")
    assert np.all(plan.alpha_deg[rows] == 0)
    assert np.max(np.abs(plan.beta_deg[rows])) > 5
    assert off_axis_deg(plan, rows, axis(*AXES[2:])).max() < 0.01


def test_pinocchio_reconstruction(planned):
    """The foot orientation from a 2-revolute pinocchio chain (T then S) equals the platform's."""
    import pinocchio as pin
    _, plan, _ = planned
    model = pin.Model()
    j1 = model.addJoint(0, pin.JointModelRevoluteUnaligned(axis(*AXES[:2])), pin.SE3.Identity(), "ttj")
    model.addJoint(j1, pin.JointModelRevoluteUnaligned(axis(*AXES[2:])), pin.SE3.Identity(), "stj")
    data = model.createData()
    idx = np.linspace(0, len(plan) - 1, 400).astype(int)
    s_df, s_inv = PatientModel(*AXES).clinical_signs()
    for k in idx:
        q = np.radians([plan.alpha_deg[k], plan.beta_deg[k]])
        pin.forwardKinematics(model, data, q)
        R_foot = data.oMi[2].rotation
        R_plat = Rotation.from_euler("ZXY", [plan.psi_deg[k], plan.theta_deg[k], plan.phi_deg[k]], degrees=True).as_matrix()
        err = np.degrees(np.linalg.norm(Rotation.from_matrix(R_foot.T @ R_plat).as_rotvec()))
        assert err < 0.01, (k, err)


def test_every_sample_within_limits(planned):
    _, plan, proto = planned
    g = plan.gimbal[:, :2]
    v, a, j = finite_differences(g, L.dt)
    assert np.all(np.abs(v) <= L.vmax * 1.01)
    assert np.all(np.abs(a) <= L.amax * 1.01)
    assert np.all(np.abs(j) <= L.jmax * 1.01)
    assert np.all(g >= L.lower_deg) and np.all(g <= L.upper_deg)
    assert np.allclose(np.diff(plan.t), L.dt)
    # joint speed cap per exercise
    for ex in proto.exercises:
        rows = np.nonzero(rows_of(plan, ex.label))[0]
        jv = np.diff(plan.joint[rows[0] - 1:rows[-1] + 1], axis=0) / L.dt
        assert np.abs(jv).max() <= ex.max_speed_dps * 1.01


def test_rom_never_exceeded(planned):
    _, plan, proto = planned
    s_df, s_inv = PatientModel(*AXES).clinical_signs()
    df, inv = s_df * plan.alpha_deg, s_inv * plan.beta_deg
    rom = proto.rom
    assert df.max() <= rom.df + 1e-9 and -df.min() <= rom.pf + 1e-9
    assert inv.max() <= rom.inv + 1e-9 and -inv.min() <= rom.ev + 1e-9
    # each exercise reaches (and does not pass) its own end points
    ex = proto.exercises[0]
    rows = rows_of(plan, ex.label)
    assert df[rows].max() == pytest.approx(ex.df_deg, abs=1e-6) and -df[rows].min() == pytest.approx(ex.pf_deg, abs=1e-6)


def test_starts_and_ends_at_rest_at_neutral(planned):
    _, plan, _ = planned
    assert plan.t[0] == 0
    for k in (0, 1, 2, -3, -2, -1):
        assert np.allclose(plan.gimbal[k], 0, atol=1e-9) and np.allclose(plan.joint[k], 0, atol=1e-9)


def test_paced_mode(tmp_path):
    PatientModel(10, 79, 42, 22).save(tmp_path / "m.json")
    rc = main(["plan", str(tmp_path / "m.json"), "--protocol", "examples/protocol_paced.toml", "--out",
               str(tmp_path / "p.csv"), "--quiet"])
    assert rc == 0
    plan = read_plan(tmp_path / "p.csv", L, tol=0.01)
    rep = np.array([s == "dfpf[1]:rep2" for s in plan.segment])
    assert rep.sum() * L.dt == pytest.approx(8.0, abs=0.011)


def test_lopsided_circumduction_warns_and_stays_inside(tmp_path, capsys):
    from ankle_ocp.app.cli import main
    from ankle_ocp.model import PatientModel

    PatientModel(12.0, 75.0, 38.0, 26.0).save(tmp_path / "m.json")
    (tmp_path / "p.toml").write_text('rest_s = 1\n[rom_deg]\ndf = 20\npf = 50\ninv = 35\nev = 15\n'
                                     '[[exercise]]\nkind = "circumduction"\ndf_deg = 3\npf_deg = 40\ninv_deg = 10\n'
                                     'ev_deg = 10\nreps = 1\nmax_speed_dps = 15\n')
    rc = main(["plan", str(tmp_path / "m.json"), "--protocol", str(tmp_path / "p.toml"), "--out", str(tmp_path / "p.csv"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 0 and "circumduction[1]: reaches PF" in err
    import json
    s = json.loads((tmp_path / "p.summary.json").read_text())
    reached = s["exercises"][0]["clinical_range_deg"]
    assert reached["pf"] <= 40.0 + 1e-6 and reached["df"] <= 3.0 + 1e-6


def test_a_protocol_within_a_patients_rom_is_written_and_read_back_equal(tmp_path):
    """``Protocol.within``: the ROM replaced, only the end points beyond it brought to it (each said);
    ``write_protocol`` writes what ``Protocol.load`` reads back equal (paced and held exercises included)."""
    from dataclasses import replace

    from ankle_ocp.rom import Rom
    from trajectories.protocol import write_protocol

    given = Protocol.load()
    paced = replace(given.exercises[0], period_s=4.5)
    given = replace(given, exercises=(paced,) + given.exercises[1:])
    rom = Rom(12, 40, 18, 9.5)
    within, notes = given.within(rom)
    assert within.rom == rom and len(notes) == 4
    assert "exercise[1].df_deg 15 deg is beyond the patient's ROM DF 12 deg: planned to 12 deg" in notes
    ends = [(e.df_deg, e.pf_deg, e.inv_deg, e.ev_deg) for e in within.exercises]
    assert ends == [(12, 30, 0, 0), (0, 0, 18, 9.5), (10, 20, 15, 9.5)]      # PF 30 < 40 and the rest left as written
    assert [e.reps for e in within.exercises] == [e.reps for e in given.exercises]
    path = write_protocol(within, tmp_path / "protocol.toml", ("for patient P0042",))
    back = Protocol.load(path)
    assert replace(back, source=within.source) == within and path.read_text().startswith("# for patient P0042\n")
    assert given.within(given.rom) == (given, [])


def _toward_end_ratio(plan, rom, signs, floor=5.0, gain=1.0):
    """Speed toward a ROM end over floor + gain x the distance left, per step (written apart from EndRange)."""
    c = plan.joint * np.asarray(signs)                      # clinical: DF and INV positive
    v, mid = np.diff(c, axis=0) / plan.dt, 0.5 * (c[1:] + c[:-1])
    hi, lo = np.array([rom.df, rom.inv]), -np.array([rom.pf, rom.ev])
    up = v / (floor + gain * np.maximum(hi - mid, 0))
    down = -v / (floor + gain * np.maximum(mid - lo, 0))
    return np.maximum(up, down).max(axis=1), hi - mid, mid - lo, v


def test_every_sample_slows_toward_the_ends_of_the_rom(planned):
    """A wrong zero or model meets the foot before the plan's end: the plan is slow there (safety H56)."""
    _, plan, proto = planned
    ratio, _, _, _ = _toward_end_ratio(plan, proto.rom, PatientModel(*AXES).clinical_signs())
    assert ratio.max() <= 1.01


def test_a_fast_protocol_meets_a_foot_8_deg_early_at_13_deg_s_or_less(tmp_path):
    """Whatever the exercise's speed (here 60 deg/s, the rig's 30 binding), within 8 deg of an end the
    joint moves toward it at most 5 + 8 deg/s; far from the ends the plan still runs at the rig's speed,
    and the whole protocol (its ends near the ROM's) costs under 15 % more time than without the slowing."""
    from trajectories.planner import plan_protocol
    proto = Protocol.from_dict({"rest_s": 0.5, "rom_deg": {"df": 20, "pf": 40, "inv": 30, "ev": 15},
                                "exercise": [{"kind": "dfpf", "df_deg": 18, "pf_deg": 35, "reps": 2, "max_speed_dps": 60},
                                             {"kind": "inev", "inv_deg": 25, "ev_deg": 12, "reps": 2, "max_speed_dps": 60},
                                             {"kind": "circumduction", "df_deg": 15, "pf_deg": 30, "inv_deg": 20,
                                              "ev_deg": 10, "reps": 1, "max_speed_dps": 60},
                                             {"kind": "dfpf", "df_deg": 18, "pf_deg": 35, "reps": 2,
                                              "max_speed_dps": 60, "period_s": 12}]})
    model = PatientModel(*AXES, side="left")
    plan = plan_protocol(model, proto, L)
    ratio, d_hi, d_lo, v = _toward_end_ratio(plan, proto.rom, model.clinical_signs())
    assert ratio.max() <= 1.01
    toward = np.where(v > 0, np.where(d_hi <= 8.0, v, 0.0), np.where(d_lo <= 8.0, -v, 0.0))
    assert toward.max() <= 13.0 * 1.01
    assert np.abs(v).max() > 25.0                               # still fast in the middle of the range
    free = plan_protocol(model, proto, L, end_range=None)
    assert plan.duration <= 1.15 * free.duration
