"""The typed pipeline under every front end: its defaults are the commands' defaults, a stop
requested from another thread ends a run or a session as Ctrl-C would with a result that says so,
and a pattern's header fields are what the session's gate reads."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from ankle_ocp.app.pipeline import (AcquireRequest, Controls, DesignRequest, Outcome, PathUnsafe, RigSpec,
                                    RunRequest, SessionRequest, acquire, check_drivable, design, run, session)
from ankle_ocp.formats.pattern import ESTABLISHED, PatternHeader, read_pattern, write_pattern_csv
from ankle_ocp.formats.runlog import read_run_log
from ankle_ocp.formats.session import read_session
from ankle_ocp.model import PatientModel, rig_axes
from ankle_ocp.rom import DEFAULT_ROM, Rom
from hil.stream import OPERATOR_STOP
from identification.design import design as design_poses
from tests.conftest import run_cli

AXES = (10.0, 79.0, 42.0, 22.0)


def twin(**kw) -> RigSpec:
    """The twin on simulated time, homed in each connection (its foot strapped at its true neutral)."""
    return RigSpec("sim", AXES, sim_fast=True, home_first=lambda text: True, **kw)


def test_the_librarys_defaults_are_the_commands(tmp_path, capsys):
    """DesignRequest() designs what 'ankle-ocp design' does with no options, and DesignOptions()
    (identification.design's defaults) is that design too: the population rule and the outward rest
    model included."""
    res = design(DesignRequest(tmp_path / "lib.csv"))
    rc, _, err = run_cli(["design", "--out", tmp_path / "cli.csv"], capsys)
    assert rc == 0, err
    cli = read_pattern(tmp_path / "cli.csv")
    lib = read_pattern(tmp_path / "lib.csv")
    assert np.array_equal(lib.poses_deg, cli.poses_deg) and lib.header == cli.header
    h = cli.header
    assert h.path_rom_excess_deg == pytest.approx(res.header.path_rom_excess_deg, abs=0.005) and h.stage == "two-stage, stage 1 of 2" and h.budget_s == 15 and h.rom == DEFAULT_ROM
    assert h.population_safety == ESTABLISHED and h.safe_coverage == 0.999 and h.rest_model == "edge-outward"
    assert h.path_rom_excess_deg <= 0.05 and h.unsafe_upper_bound <= 0.001
    bare = design_poses(DEFAULT_ROM, None, 15.0)
    assert np.allclose(bare.poses_deg, cli.poses_deg, atol=5e-5)        # the CSV keeps 4 decimals
    assert bare.info.population_safety.established and bare.info.rest == "edge-outward"


def test_pattern_header_fields_round_trip_and_gate_the_session(tmp_path):
    header = PatternHeader(designed_by="ankle-ocp design", stage="one-shot", side="left", rom=Rom(20, 40, 30, 15),
                           budget_s=60.0, path_rom_excess_deg=0.0, population_safety=ESTABLISHED, safe_coverage=0.999,
                           unsafe_upper_bound=0.00092, safe_population="the prior", predicted_sd_deg=(0.1, 0.2),
                           n_poses=2, total_s=9.5)
    path = write_pattern_csv(tmp_path / "p.csv", np.array([[1.5, 0.0], [3.0, 1.5]]), np.array([2.0, 4.0]),
                             ["a sentence for the reader: along the path between them 9.99 deg"], header)
    text = path.read_text()
    assert "# rom_deg: 20,40,30,15 (DF,PF,INV,EV)" in text and "# population_safety: established" in text
    assert read_pattern(path).header == header
    check_drivable(path)                                                   # fields say safe: driven
    for old, new, why in (("path_rom_excess_deg: 0.00", "path_rom_excess_deg: 0.30", "leaves the ROM by 0.30 deg"),
                          ("population_safety: established", "population_safety: not established",
                           "population_safety: not established"),
                          ("safe_coverage: 0.999", "safe_coverage: 0.99", "safe for 99.9 %")):
        path.write_text(text.replace(old, new))
        with pytest.raises(PathUnsafe, match=why):
            check_drivable(path)
    # a pattern without the fields (hand-written, an older design): read as before, its fields None
    path.write_text("".join(ln + "\n" for ln in text.splitlines() if ":" not in ln or not ln.startswith("# ")))
    old = read_pattern(path)
    assert old.header == PatternHeader() and old.poses_deg.tolist() == [[1.5, 0.0], [3.0, 1.5]]
    with pytest.raises(PathUnsafe, match="does not give the path's excess"):
        check_drivable(path)


def test_a_stop_requested_from_another_thread_ends_a_run_as_stopped_by_operator(plan_files, tmp_path):
    plan_path, _ = plan_files
    stop, rows, seen = threading.Event(), [], threading.Event()

    def observe(row):
        rows.append(row)
        if row.phase == "plan" and len(rows) > 150:
            seen.set()

    box = {}
    req = RunRequest(plan_path, twin(), tmp_path / "log.csv", controls=Controls(stop=stop, observer=observe))
    worker = threading.Thread(target=lambda: box.update(res=run(req)))
    worker.start()
    assert seen.wait(60)
    stop.set()
    worker.join(60)
    res = box["res"]
    assert res.outcome is Outcome.OPERATOR and res.stop_reason == OPERATOR_STOP and OPERATOR_STOP in res.message
    assert res.report.after_stop == "soft stop, then back to neutral" and not res.report.completed
    assert res.plan_hash and res.model_hash and res.files == (tmp_path / "log.csv",)
    log = read_run_log(tmp_path / "log.csv")
    assert {"stop", "park"} <= set(log["phase"]) and any(OPERATOR_STOP in c for c in log.comments)
    assert rows[-1].phase == "park" and rows[-1].df_deg is not None       # joint angles about the model's axes


def test_a_stop_requested_during_a_session_keeps_its_files_and_says_where(tmp_path):
    stop, settled = threading.Event(), []

    def observe(row):
        settled.append(row.phase == "settle")
        if sum(settled) > 150:
            stop.set()                   # the console's stop button, a few poses into the first acquisition

    folder = tmp_path / "DIR"
    res = session(SessionRequest(folder, twin(side="right"), duration_s=30.0, first_s=15.0, refine=False,
                                 controls=Controls(stop=stop, observer=observe)))
    assert res.outcome is Outcome.OPERATOR and res.stop.index == 2 and res.stop.stage.key == "acquire1"
    assert set(res.stop.kept) == {"pattern_first.csv", "session_first.csv"} and res.stop.redo is None
    cut = read_session(folder / "session_first.csv")
    assert cut.n >= 1 and cut.header.stopped is not None and OPERATOR_STOP in cut.header.stopped
    assert not (folder / "model_first.json").exists()
    assert res.acquisitions[0].outcome is Outcome.OPERATOR and res.acquisitions[0].path == folder / "session_first.csv"


def test_the_acquisition_refuses_what_it_cannot_drive_before_the_rig_opens(tmp_path, monkeypatch):
    from hil import rig as rigs

    monkeypatch.setattr(rigs, "open_rig", lambda *a, **k: pytest.fail("a rig was opened"))
    for req, word in ((AcquireRequest(twin(), tmp_path / "s.csv", "grid:20:5"), "joint-space envelope"),
                      (AcquireRequest(twin(), tmp_path / "s.csv", envelope=False, rom=Rom()), "--no-envelope"),
                      (AcquireRequest(twin(), tmp_path / "s.csv", settle_ms=50, continuous=True), "--settle-ms"),
                      (AcquireRequest(RigSpec("emulator", sim_fast=True), tmp_path / "s.csv"), "--sim-fast")):
        with pytest.raises(Exception, match=word) as exc:
            acquire(req)
        assert getattr(exc.value, "exit_code", None) == 2, exc.value
    assert not (tmp_path / "s.csv").exists()


def test_a_stop_requested_during_the_rom_assessment_returns_to_neutral_and_writes_nothing(tmp_path):
    """The rom stage answers the console's stop as Ctrl-C: soft stop, back to neutral, no file; the
    result keeps the directions done."""
    from ankle_ocp.app.pipeline import RomRequest, rom
    from ankle_ocp.model import PatientModel

    PatientModel(*AXES).save(tmp_path / "model.json")
    stop, rows = threading.Event(), []

    def observe(row):
        rows.append(row)
        if row.inv_deg is not None and row.inv_deg < -3.0:
            stop.set()                   # a few degrees into eversion, the second direction

    res = rom(RomRequest(tmp_path / "model.json", twin(sim_rom=Rom(15.0, 30.0, 30.0, 12.0)), directions=("DF", "EV"),
                         controls=Controls(stop=stop, observer=observe)))
    assert res.outcome is Outcome.OPERATOR and "stopped by operator" in res.message
    assert not res.path.exists() and res.files == ()
    done = res.assessment.directions
    assert [d.name for d in done] == ["DF"] and done[0].stopped_by == "resistance" and abs(done[0].onset_deg - 15) < 1
    end = rows[-1]
    assert end.phase == "park" and abs(end.psi_deg) < 0.5 and abs(end.theta_deg) < 0.5


@pytest.mark.parametrize("wrong", ["another patient's", "the mirrored foot"])
@pytest.mark.parametrize("continuous", [False, True])
def test_acquire_with_a_wrong_model_is_stopped_by_the_model_check(tmp_path, capsys, fast_rig, wrong, continuous):
    """``acquire --model`` checks that the foot moves as the model predicts: this patient's model
    (its cones) acquires to the end; another patient's, or the model of the mirrored foot (the
    other foot's axes in the rig), is stopped with one line and the samples so far are kept."""
    rom = ["--rom", "20,50,35,25", "--pattern", "grid:8:3"] + (["--continuous"] if continuous else [])
    own, bad = tmp_path / "own.json", tmp_path / "wrong.json"
    PatientModel(*AXES, ttj_ci95_deg=1.0, stj_ci95_deg=2.0).save(own)
    axes = (14.0, 72.0, 35.0, 28.0) if wrong == "another patient's" else rig_axes(AXES, "left")
    PatientModel(*axes, ttj_ci95_deg=1.0, stj_ci95_deg=2.0).save(bad)
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--model", own, "--out", tmp_path / "own.csv"] + rom, capsys)
    assert rc == 0, err
    assert "# model consistency: the platform yaw against own.json's chain" in (tmp_path / "own.csv").read_text()
    rc, out, err = run_cli(["acquire", "--rig", "sim", "--model", bad, "--out", tmp_path / "bad.csv"] + rom, capsys)
    assert rc == 3, err
    assert len(err.strip().splitlines()) == 1 and "the foot does not move as model wrong.json predicts" in err, err
    text = (tmp_path / "bad.csv").read_text()
    assert "stopped after" in text and "the foot does not move as model wrong.json predicts" in text
    rig = fast_rig[0][-1]
    assert not rig.enabled and abs(rig.truth()["psi"]) < 0.5 and abs(rig.truth()["theta"]) < 0.5
