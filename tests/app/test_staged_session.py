"""``ankle-ocp session`` (its default, as many stages as pay): stages while they pay, each designed
for the patients the estimate so far allows and gated as a second stage is, a stop that says why
(typed), and ``--resume`` of a stopped one."""
from __future__ import annotations

import shlex

from ankle_ocp.app.pipeline import Outcome, RigSpec, SessionRequest, session
from ankle_ocp.formats.pattern import read_pattern
from ankle_ocp.formats.session import CONTINUOUS, read_session
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from identification.design_options import PATH_ROM_TOL_DEG
from identification.stages import StopReason
from tests.conftest import run_cli
from tests.helpers import fast_sim_factory
from hil import rig as rigs

#: the demo's patient: a left foot far from the population mean (two stages leave its STJ cone wide)
AXES = (14.0, 72.0, 35.0, 28.0)


def twin() -> RigSpec:
    return RigSpec("sim", AXES, "left", sim_fast=True, home_first=lambda text: True)


def test_a_staged_session_goes_on_while_the_cones_are_wide_and_stops_at_the_target(tmp_path):
    folder = tmp_path / "DIR"
    res = session(SessionRequest(folder, twin(), current_limit_a=0.75))
    assert res.outcome is Outcome.COMPLETED and res.stopped_because is StopReason.TARGET
    assert len(res.acquisitions) > 2, [s.stage.key for s in res.stages]
    assert {a.request.current_limit_a for a in res.acquisitions} == {0.75}         # every stage's acquisition
    after_two = PatientModel.load(folder / "model_2.json")
    assert max(after_two.ttj_ci95_deg, after_two.stj_ci95_deg) > 0.2        # two stages were not enough
    # every later pattern is gated as a second stage is: path inside the ROM, the population rule established
    later = [s for s in res.stages if s.stage.key.startswith("design") and s.stage.key != "design1"]
    driven = [s.result.path for s in later if s.result.path is not None]
    assert len(driven) == len(res.acquisitions) - 1
    for path in driven:
        h = read_pattern(path).header
        assert h.established and h.safe_coverage >= 0.999 and h.path_rom_excess_deg <= PATH_ROM_TOL_DEG, path
        assert h.safe_population == "the patients the estimate allows"
    assert res.decisions[-1]["stop"] == StopReason.TARGET.value
    kinds = [read_session(a.path).header.acquisition for a in res.acquisitions]
    assert kinds[-1] == CONTINUOUS and CONTINUOUS not in kinds[:2]     # the sweep at the end, where it paid
    m, truth = res.model, PatientModel(*AXES, side="left")
    assert m.ttj_ci95_deg <= 0.2 and m.stj_ci95_deg <= 0.2
    e = (axis_angle_between_deg(m.ttj_axis(), truth.ttj_axis()), axis_angle_between_deg(m.stj_axis(), truth.stj_axis()))
    assert e[0] <= m.ttj_ci95_deg and e[1] <= m.stj_ci95_deg, (e, m.ttj_ci95_deg, m.stj_ci95_deg, kinds)


def test_the_command_says_why_a_staged_session_stopped(tmp_path, capsys):
    base = ["session", "--rig", "sim", "--sim-fast", "--home", "--confirm", "--sim-axes", ",".join(map(str, AXES)),
            "--side", "left"]
    # 5 s left after the first stage: too little for another (at least 8 s)
    rc, out, err = run_cli(base + ["--duration-s", "20", "--out", tmp_path / "A"], capsys)
    assert rc == 0, err
    assert "done after 1 stage(s): budget spent" in out and (tmp_path / "A" / "model.json").exists()
    # a target the first stage already meets
    rc, out, err = run_cli(base + ["--target-cone-deg", "90", "--out", tmp_path / "B"], capsys)
    assert rc == 0, err
    assert "done after 1 stage(s): target reached" in out and "both within 90 deg" in out
    rc, out, err = run_cli(base + ["--target-cone-deg", "0", "--out", tmp_path / "C"], capsys)
    assert rc == 2 and "--target-cone-deg" in err and not (tmp_path / "C").exists()
    rc, out, err = run_cli(base + ["--staged", "--two-stage", "--out", tmp_path / "D"], capsys)
    assert rc == 2 and "--two-stage" in err and not (tmp_path / "D").exists()


def test_a_short_budget_ends_in_a_joint_fit_of_every_stage(tmp_path, capsys):
    """30 s for the demo's patient (a left foot far from the population mean): a continuous second
    stage, then the joint fit of both acquisitions converges (its last step within 1 % of an sd)."""
    truth = PatientModel(14.0, 72.0, 35.0, 28.0, side="left")
    rc, out, err = run_cli(["session", "--rig", "sim", "--sim-fast", "--home", "--confirm", "--sim-axes", "14,72,35,28",
                            "--side", "left", "--duration-s", "30", "--out", tmp_path / "S"], capsys)
    assert rc == 0, err
    assert "done after 2 stage(s): budget spent" in out, out
    assert read_session(tmp_path / "S" / "session_second.csv").header.acquisition == CONTINUOUS
    m = PatientModel.load(tmp_path / "S" / "model.json")
    assert axis_angle_between_deg(m.ttj_axis(), truth.ttj_axis()) < 2 * m.ttj_ci95_deg
    assert axis_angle_between_deg(m.stj_axis(), truth.stj_axis()) < 2 * m.stj_ci95_deg


def test_a_stopped_session_is_resumed_from_the_stages_written(tmp_path, capsys, monkeypatch):
    """The stop button in the second acquisition: the first stage and its fit are reused, the next
    stage decided and designed again from them (the same pattern), the cut-off recording kept aside
    and acquired again, and the session completes as one that was never stopped."""
    made: list = []
    stop = (3.0, lambda r: len(made) == 4 and r.set_button(True))         # in the second run's second acquisition
    monkeypatch.setattr(rigs, "open_rig", fast_sim_factory(made, [stop]))
    base = ["session", "--rig", "sim", "--sim-axes", "14,75,38,26", "--duration-s", "30", "--no-refine"]
    rc, _, err = run_cli(base + ["--out", tmp_path / "A"], capsys)        # never stopped: the reference
    assert rc == 0 and len(made) == 2, err
    rc, _, err = run_cli(base + ["--out", tmp_path / "B"], capsys)
    line = err.strip()
    assert rc == 3 and len(line.splitlines()) == 1 and "stop_button" in line, err
    assert "stopped at stage 5 (acquisition 2" in line and len(made) == 4, line
    first = {n: (tmp_path / "B" / n).read_bytes() for n in ("session_first.csv", "model_first.json")}
    resume = shlex.split(line.split("continue with: ", 1)[1])
    assert resume[:2] == ["ankle-ocp", "session"] and resume[-1] == "--resume", resume
    made.clear()
    rc, out, err = run_cli(resume[1:], capsys)
    assert rc == 0, err
    assert "stage 2 first acquisition: using" in out and "was cut off; kept as session_second.stopped-1.csv" in out
    assert len(made) == 1 and all((tmp_path / "B" / n).read_bytes() == b for n, b in first.items())
    assert read_session(tmp_path / "B" / "session_second.stopped-1.csv").header.stopped is not None
    a, b = tmp_path / "A", tmp_path / "B"
    assert (b / "pattern_second.csv").read_text() == (a / "pattern_second.csv").read_text().replace(str(a), str(b))
    ma, mb = PatientModel.load(a / "model.json"), PatientModel.load(b / "model.json")
    used = [[(x["mode"], x["rows_recorded"]) for x in m.extra["fit"]["acquisitions"]] for m in (ma, mb)]
    assert used[0] == used[1] and len(used[0]) >= 2, used
    assert axis_angle_between_deg(ma.stj_axis(), mb.stj_axis()) < 0.5 * ma.stj_ci95_deg
