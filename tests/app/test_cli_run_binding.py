"""Plan, model and patient bound together (issue 17, item 2): ``run`` refuses a plan whose CSV was
edited, that was made for another patient's model or rig, whose joint columns disagree with the
gimbal angles or leave the ROM; ``plan`` and ``run`` refuse a model that is not a physical ankle.
Every refusal is exit 2 with one line naming the file and the mismatch, before anything moves."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ankle_ocp.formats.plan import Plan, read_plan, samples_hash, summary_path, write_plan, write_summary
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, model_hash
from tests.conftest import run_cli
from trajectories.protocol import Protocol

AXES = (10.0, 79.0, 42.0, 22.0)
OTHER = (14.0, 75.0, 36.0, 28.0)
PROTOCOL_TOML = """rest_s = 0.3
[rom_deg]
df = 20
pf = 30
inv = 35
ev = 15
[[exercise]]
kind = "dfpf"
df_deg = 8
pf_deg = 29.5
reps = 1
max_speed_dps = 20
"""


@pytest.fixture(scope="module")
def bound(tmp_path_factory):
    """A short dfpf plan to PF 29.5 deg (ROM PF 30), its model, summary and protocol."""
    from trajectories.planner import plan_protocol
    from trajectories.protocol import Protocol

    d = tmp_path_factory.mktemp("bound")
    PatientModel(*AXES).save(d / "model.json")
    PatientModel(*OTHER).save(d / "other.json")
    (d / "protocol.toml").write_text(PROTOCOL_TOML)
    plan = plan_protocol(PatientModel(*AXES), Protocol.load(d / "protocol.toml"), RigLimits())
    plan.summary["model"] = str(d / "model.json")
    write_plan(plan, d / "plan.csv")
    write_summary(plan, summary_path(d / "plan.csv"))
    return d


@pytest.fixture
def moved(monkeypatch):
    """Records every rig opened by ``run`` (a refusal must open none)."""
    from hil import rig as rigs

    opened = []

    def no_rig(*a, **kw):
        opened.append(a)
        raise AssertionError("a rig was opened")

    monkeypatch.setattr(rigs, "open_rig", no_rig)
    return opened


def _copy(bound, tmp_path, name="plan.csv"):
    p = tmp_path / name
    p.write_text((bound / "plan.csv").read_text())
    summary_path(p).write_text(summary_path(bound / "plan.csv").read_text())
    return p


def _edited(bound, tmp_path, scale=1.18, slow=1.5):
    """The issue's edit: psi scaled by 1.18 and the plan slowed by 1.5, resampled smoothly (quintic
    spline) so that every gimbal velocity/acceleration/jerk check of the reader passes."""
    from scipy.interpolate import make_interp_spline  # local import: only this test resamples

    limits = RigLimits()
    src = read_plan(bound / "plan.csv", limits)
    t_new = np.arange(int(round(src.duration * slow / src.dt)) + 1) * src.dt
    t_old = np.minimum(t_new / slow, src.t[-1])
    cols = np.column_stack([src.gimbal, src.joint])
    res = make_interp_spline(src.t, cols, k=5)(t_old)
    res[:, 0] *= scale
    for k in (0, 1, -1, -2):                       # at rest at neutral, as the reader demands
        res[k, :2] = 0.0
    seg = [src.segment[min(int(round(x / src.dt)), len(src) - 1)] for x in t_old]
    p = _copy(bound, tmp_path, "edited.csv")
    write_plan(Plan(t_new, res[:, :3], res[:, 3:], seg, src.dt), p)
    edited = read_plan(p, limits)                  # the gimbal checks all pass: only the binding catches it
    return p, edited


def _refused(rc, err, *needles):
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, (n, err)


def test_untouched_plan_runs(bound, tmp_path, capsys, fast_rig):
    p = _copy(bound, tmp_path)
    rc, out, err = run_cli(["run", p, "--rig", "sim", "--model", bound / "model.json", "--log", tmp_path / "l.csv"],
                           capsys)
    assert rc == 0, err
    assert "run completed" in out
    s = json.loads(summary_path(p).read_text())
    assert s["model_hash"] == model_hash(PatientModel(*AXES)) and s["rom_deg"]["pf"] == 30
    assert s["limits"] == RigLimits().to_dict() and s["plan_samples_hash"] == samples_hash(read_plan(p))


def test_edited_plan_is_refused_before_anything_moves(bound, tmp_path, capsys, moved):
    p, edited = _edited(bound, tmp_path)
    # summary left alone: the samples hash gives it away
    rc, _, err = run_cli(["run", p, "--rig", "sim", "--model", bound / "model.json", "--log", tmp_path / "l.csv"],
                         capsys)
    _refused(rc, err, "edited.csv", "plan_samples_hash")
    # summary's hash forged too: the joint columns no longer agree with psi under the model
    s = json.loads(summary_path(p).read_text())
    s["plan_samples_hash"] = samples_hash(edited)
    summary_path(p).write_text(json.dumps(s))
    rc, _, err = run_cli(["run", p, "--rig", "sim", "--model", bound / "model.json", "--log", tmp_path / "l.csv"],
                         capsys)
    _refused(rc, err, "edited.csv", "disagree with psi_deg")
    # the joint columns made consistent with the edited psi/theta: they leave the ROM (PF ~34.8 > 30)
    from trajectories.paths import GimbalMap  # local import: the planner's map, for the forgery only
    from scipy.optimize import least_squares  # local import: only this test inverts the map

    gm = GimbalMap(PatientModel(*AXES))
    joint = edited.joint * np.array([1.18, 1.0])
    sol = least_squares(lambda x: (gm.gimbal(x.reshape(-1, 2))[:, :2] - edited.gimbal[:, :2]).ravel(),
                        joint.ravel(), xtol=1e-12, ftol=1e-12)
    forged = Plan(edited.t, np.column_stack([edited.gimbal[:, :2], gm.gimbal(sol.x.reshape(-1, 2))[:, 2]]),
                  sol.x.reshape(-1, 2), edited.segment, edited.dt)
    write_plan(forged, p)
    s["plan_samples_hash"] = samples_hash(read_plan(p))
    summary_path(p).write_text(json.dumps(s))
    rc, _, err = run_cli(["run", p, "--rig", "sim", "--model", bound / "model.json", "--log", tmp_path / "l.csv"],
                         capsys)
    _refused(rc, err, "edited.csv", "PF 3", "ROM PF 30")
    assert not moved and not (tmp_path / "l.csv").exists()


def test_plan_without_summary_is_refused(bound, tmp_path, capsys, moved):
    p = _copy(bound, tmp_path)
    summary_path(p).unlink()
    rc, _, err = run_cli(["run", p, "--rig", "sim", "--log", tmp_path / "l.csv"], capsys)
    _refused(rc, err, "plan.csv", "no summary")
    assert not moved


def test_plan_with_another_patients_model_is_refused(bound, tmp_path, capsys, moved):
    p = _copy(bound, tmp_path)
    rc, _, err = run_cli(["run", p, "--rig", "sim", "--model", bound / "other.json", "--log", tmp_path / "l.csv"],
                         capsys)
    _refused(rc, err, "plan.csv", "another model than", "other.json")
    assert not moved


def test_plan_for_other_rig_limits_is_refused(bound, tmp_path, capsys, moved):
    p = _copy(bound, tmp_path)
    rig = tmp_path / "rig.toml"
    rig.write_text("[gimbal]\nrange_deg = [[-40.0, 40.0], [-40.0, 40.0]]\n")
    rc, _, err = run_cli(["run", p, "--rig", "sim", "--rig-config", rig, "--log", tmp_path / "l.csv"], capsys)
    _refused(rc, err, "plan.summary.json", "rig.toml", "range_deg")
    assert not moved


def _model_file(d, name, ttj, stj, ci=None):
    m = {"schema": "ankle-ocp/model/1", "side": "right",
         "ttj": {"theta_z_deg": ttj[0], "theta_y_deg": ttj[1], "ci95_deg": ci},
         "stj": {"phi_z_deg": stj[0], "phi_y_deg": stj[1], "ci95_deg": ci}}
    (d / name).write_text(json.dumps(m))
    return d / name


@pytest.mark.parametrize("name, ttj, stj, ci, needle", [
    ("tz500.json", (500.0, 79.0), (42.0, 22.0), None, "theta_z_deg"),
    ("parallel.json", (35.0, 50.0), (35.0, 55.0), None, "parallel"),
    ("cones60.json", AXES[:2], AXES[2:], 60.0, "ci95_deg"),
])
def test_non_physical_model_is_refused_by_plan_and_run(bound, tmp_path, capsys, moved, name, ttj, stj, ci, needle):
    bad = _model_file(tmp_path, name, ttj, stj, ci)
    rc, _, err = run_cli(["plan", bad, "--protocol", bound / "protocol.toml", "--out", tmp_path / "p.csv"], capsys)
    _refused(rc, err, name, needle)
    assert not (tmp_path / "p.csv").exists()
    p = _copy(bound, tmp_path)
    rc, _, err = run_cli(["run", p, "--rig", "sim", "--model", bad, "--log", tmp_path / "l.csv"], capsys)
    _refused(rc, err, name, needle)
    assert not moved


def test_the_twin_simulates_the_plans_foot_unless_side_is_given(tmp_path, capsys, fast_rig):
    """A left foot's plan: the twin's foot is the model's left foot (it simulated a right foot
    before, whatever the plan); --side still says otherwise."""
    from trajectories.planner import plan_protocol  # noqa: PLC0415
    model = PatientModel(9.0, 76.0, 55.0, 20.0, side="left")
    model.save(tmp_path / "model.json")
    proto = Protocol.from_dict({"rest_s": 0.3, "rom_deg": {"df": 20, "pf": 50, "inv": 35, "ev": 15},
                                "exercise": [{"kind": "dfpf", "df_deg": 5, "pf_deg": 5, "reps": 1, "max_speed_dps": 20}]})
    plan = plan_protocol(model, proto, RigLimits())
    plan.summary["model"] = str(tmp_path / "model.json")
    write_plan(plan, tmp_path / "plan.csv")
    write_summary(plan, summary_path(tmp_path / "plan.csv"))
    made, _ = fast_rig
    rc, _, err = run_cli(["run", tmp_path / "plan.csv", "--rig", "sim", "--sim-axes", "9,76,55,20", "--log",
                          tmp_path / "log.csv"], capsys)
    assert rc == 0 and made[-1].side == "left", err
    rc, _, err = run_cli(["run", tmp_path / "plan.csv", "--rig", "sim", "--sim-axes", "9,76,55,20", "--side", "right",
                          "--log", tmp_path / "log2.csv"], capsys)
    assert made[-1].side == "right" and "the right foot is in the rig" in err, err


def test_a_plan_that_does_not_slow_toward_the_roms_ends_is_refused(bound, tmp_path, capsys, moved):
    """A plan made without the end-range speed (an older planner, or a file written by hand with a
    consistent summary): every other binding holds, the host still refuses it (safety H56)."""
    from trajectories.planner import plan_protocol

    plan = plan_protocol(PatientModel(*AXES), Protocol.load(bound / "protocol.toml"), RigLimits(), end_range=None)
    plan.summary["model"] = str(bound / "model.json")
    p = tmp_path / "old.csv"
    write_plan(plan, p)
    write_summary(plan, summary_path(p))
    rc, _, err = run_cli(["run", p, "--rig", "sim", "--model", bound / "model.json", "--log", tmp_path / "l.csv"],
                         capsys)
    _refused(rc, err, "old.csv", "the plan moves toward PF at", "left to the summary's ROM", "re-plan")
    assert not moved and not (tmp_path / "l.csv").exists()
