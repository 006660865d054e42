"""``ankle-ocp session --two-stage`` on the twin (simulated clock): the two-stage designed acquisition
in one step recovers the hidden axes; a stop in the second acquisition keeps what was written and
names the command that continues; bad input is refused before anything moves. (The session's
default, as many stages as pay: tests/app/test_staged_session.py.)"""
from __future__ import annotations

import contextlib
import io
import re
import shlex
import shutil

import pytest

from ankle_ocp.app.pipeline import identifications
from ankle_ocp.app.cli import main
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.formats.session import read_session
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from hil import rig as rigs
from tests.conftest import run_cli
from tests.helpers import fast_sim_factory

HIDDEN = (14.0, 75.0, 38.0, 26.0)
#: short enough for a test, long enough that the first session determines both axes
BASE = ["session", "--two-stage", "--rig", "sim", "--sim-axes", ",".join(map(str, HIDDEN)), "--duration-s", "30",
        "--first-s", "15", "--no-refine"]
FIRST_STAGES = ("pattern_first.csv", "session_first.csv", "model_first.json", "pattern_second.csv")


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """One whole session on the twin: (folder, exit code, stdout, stderr, rigs made)."""
    folder = tmp_path_factory.mktemp("session") / "DIR"
    made: list = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rigs, "open_rig", fast_sim_factory(made, []))
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main([*BASE, "--out", str(folder)])
    return folder, rc, out.getvalue(), err.getvalue(), made


def test_session_writes_both_sessions_patterns_and_a_model_near_the_truth(full, capsys):
    folder, rc, out, err, made = full
    assert rc == 0, err
    for name in (*FIRST_STAGES, "session_second.csv", "model.json"):
        assert (folder / name).is_file(), name
    for k in range(1, 7):
        assert f"session: stage {k}/6" in out
    assert len(made) == 2 and all(not r.enabled for r in made)        # both acquisitions ended motors off
    m = PatientModel.load(folder / "model.json")
    assert len(m.extra["sessions"]) == 2                                 # the joint fit of both sessions
    truth = PatientModel(*HIDDEN)
    ttj = axis_angle_between_deg(m.ttj_axis(), truth.ttj_axis())
    stj = axis_angle_between_deg(m.stj_axis(), truth.stj_axis())
    assert ttj < 1.0 and ttj <= m.ttj_ci95_deg, (ttj, m.ttj_ci95_deg)
    assert stj <= m.stj_ci95_deg, (stj, m.stj_ci95_deg)
    first = PatientModel.load(folder / "model_first.json")
    assert m.stj_ci95_deg < first.stj_ci95_deg                          # the second stage narrowed the cone
    rc, _, err = run_cli(["report", folder], capsys)                     # the report reads both sessions
    assert rc == 0, err
    assert "session_first.csv + session_second.csv" in (folder / "report.html").read_text()


def test_stop_in_second_acquisition_keeps_first_session_and_names_resume(full, tmp_path, capsys, fast_rig):
    src = full[0]
    folder = tmp_path / "DIR"
    folder.mkdir()
    for name in FIRST_STAGES:
        shutil.copy(src / name, folder / name)
    before = {n: (folder / n).read_bytes() for n in FIRST_STAGES}
    made, events = fast_rig
    events.append((3.0, lambda r: r.set_button(True)))                  # the stop button, 3 s into the acquisition
    rc, out, err = run_cli([*BASE, "--out", folder, "--resume"], capsys)
    assert rc == 3, err
    line = err.strip()
    assert len(line.splitlines()) == 1, err
    assert "stage 5/6 (second acquisition)" in line and "stop_button" in line
    assert "session_first.csv" in line and "model_first.json" in line
    assert all((folder / n).read_bytes() == b for n, b in before.items())      # nothing written before is touched
    cut = read_session(folder / "session_second.csv")
    assert 1 <= cut.n and cut.header.stopped is not None
    assert not (folder / "model.json").exists()
    assert "stage 1/6 first design (population-safe): using" in out and len(made) == 1
    # the command it names continues: the cut-off session is kept aside, the second one acquired again
    events.clear()
    resume = shlex.split(line.split("continue with: ", 1)[1])
    assert resume[:2] == ["ankle-ocp", "session"] and "--resume" in resume
    rc, out, err = run_cli(resume[1:], capsys)
    assert rc == 0, err
    assert (folder / "session_second.stopped-1.csv").read_bytes().count(b"\n") > 0
    assert read_session(folder / "session_second.csv").header.stopped is None
    assert len(PatientModel.load(folder / "model.json").extra["sessions"]) == 2


def test_force_keeps_recorded_sessions_and_ctrl_c_names_the_stage(full, tmp_path, capsys, fast_rig):
    folder = tmp_path / "DIR"
    folder.mkdir()
    for name in (*FIRST_STAGES, "session_second.csv"):
        shutil.copy(full[0] / name, folder / name)
    made, events = fast_rig
    events.append((2.0, lambda r: r.interrupt()))                        # Ctrl-C 2 s into the first acquisition
    rc, out, err = run_cli([*BASE, "--out", folder, "--force"], capsys)
    assert rc == 130, err
    line = err.strip()
    assert len(line.splitlines()) == 1 and "stage 2/6 (first acquisition)" in line and "interrupted" in line, err
    assert "--resume" in line and "pattern_first.csv" in line
    assert "stage 1/6 first design (population-safe) ->" in out and "is kept; kept as session_first.earlier-1.csv" in out
    # --force replaced the pattern (designed again) but kept both recorded sessions, under new names or untouched
    assert (folder / "session_first.earlier-1.csv").read_bytes() == (full[0] / "session_first.csv").read_bytes()
    assert (folder / "session_second.csv").read_bytes() == (full[0] / "session_second.csv").read_bytes()
    assert read_session(folder / "session_first.csv").n >= 1 and not made[0].enabled


def test_a_pattern_whose_path_leaves_the_rom_is_not_driven(full, tmp_path, capsys, fast_rig):
    folder = tmp_path / "DIR"
    folder.mkdir()
    for name in FIRST_STAGES:
        shutil.copy(full[0] / name, folder / name)
    p2 = folder / "pattern_second.csv"
    text, n = re.subn(r"path_rom_excess_deg: \S+", "path_rom_excess_deg: inf", p2.read_text())
    assert n == 1
    p2.write_text(text)                   # as design writes it when a pose is unreachable for some prior point
    rc, _, err = run_cli([*BASE, "--out", folder, "--resume"], capsys)
    assert rc == 3 and "stage 5/6 (second acquisition)" in err and "leaves the ROM by inf deg" in err, err
    assert not fast_rig[0] and not (folder / "session_second.csv").exists()     # the rig was not even opened
    how = err.split("continue with: ", 1)[1]
    assert how.startswith("ankle-ocp design ") and "pattern_second.csv --force" in how and "--resume" in how, how
    p2.write_text(text.replace("path_rom_excess_deg: inf", "path_rom_excess: inf"))
    rc, _, err = run_cli([*BASE, "--out", folder, "--resume"], capsys)    # a header that does not say: refused too
    assert rc == 3 and "does not give the path's excess" in err and not fast_rig[0], err
    # an older or hand-written pattern without the fields: the session refuses it, acquire still reads it
    p2.write_text("".join(ln + "\n" for ln in text.splitlines() if not re.match(r"# [a-z_]+: ", ln)))
    rc, _, err = run_cli([*BASE, "--out", folder, "--resume"], capsys)
    assert rc == 3 and "does not give the path's excess" in err and len(err.strip().splitlines()) == 1, err
    assert len(parse_pattern(str(p2))) == len(parse_pattern(str(full[0] / "pattern_second.csv")))


def test_a_pattern_not_shown_safe_for_its_population_is_not_driven(full, tmp_path, capsys, fast_rig):
    """The second pattern's header must say the population rule was established over the patients the
    estimate allows (design refuses otherwise; an edited or foreign pattern may not say so)."""
    folder = tmp_path / "DIR"
    folder.mkdir()
    for name in FIRST_STAGES:
        shutil.copy(full[0] / name, folder / name)
    p2 = folder / "pattern_second.csv"
    text = p2.read_text()
    assert "fresh patients drawn from the patients the estimate allows" in text and "99.9 % safe established" in text
    assert "population_safety: established" in text
    p2.write_text(text.replace("population_safety: established", "population_safety: not established"))
    rc, _, err = run_cli([*BASE, "--out", folder, "--resume"], capsys)
    assert rc == 3 and "stage 5/6 (second acquisition)" in err and "safe for 99.9 % of the patients" in err, err
    assert not fast_rig[0] and not (folder / "session_second.csv").exists()     # the rig was not even opened


def test_second_stage_at_the_default_budget_is_reachable_and_driven(full, tmp_path, capsys, fast_rig):
    """At the default 60 s / 15 s the naive second design has poses some patient of the first estimate
    cannot follow; designed again away from the edge of reach, it is driven and the session completes."""
    folder = tmp_path / "DIR"
    folder.mkdir()
    for name in FIRST_STAGES[:3]:                                        # the first stage is the same at 15 s
        shutil.copy(full[0] / name, folder / name)
    default = [a for a in BASE if a not in ("--duration-s", "30", "--no-refine")]   # the defaults, Ipopt too
    rc, out, err = run_cli([*default, "--out", folder, "--resume"], capsys)
    assert rc == 0, err
    header = (folder / "pattern_second.csv").read_text()
    assert "budget 45 s" in out and "along the path between them 0.00 deg" in header
    assert "drawn from the patients the estimate allows" in header and "99.9 % safe established" in header
    assert len(PatientModel.load(folder / "model.json").extra["sessions"]) == 2 and len(fast_rig[0]) == 1


def test_a_refused_stage_names_its_own_command(full, tmp_path, capsys, fast_rig):
    folder = tmp_path / "DIR"
    folder.mkdir()
    shutil.copy(full[0] / "pattern_first.csv", folder / "pattern_first.csv")
    # a whole first session of 4 poses 1 deg apart: a model with 14 deg sd, for which stage 2 finds no reachable pattern
    rc, _, err = run_cli(["simulate", "--axes", ",".join(map(str, HIDDEN)), "--pattern", "grid:1:2",
                          "--out", folder / "session_first.csv"], capsys)
    assert rc == 0, err
    rc, out, err = run_cli([*BASE, "--out", folder, "--resume"], capsys)
    line = err.strip().splitlines()[-1]
    assert rc == 3 and line.startswith("ankle-ocp session: stopped at stage 4/6 (second design"), err
    assert "stage 2/6 first acquisition: using" in out and not fast_rig[0]          # the whole session was reused
    how = line.split("continue with: ", 1)[1]
    assert how.startswith("ankle-ocp design ") and "--model" in how and "--resume" in how, how
    assert (folder / "model_first.json").is_file() and not (folder / "pattern_second.csv").exists()


def test_the_zero_check_of_acquire_applies_and_home_passes_through(full, tmp_path, capsys):
    folder = tmp_path / "DIR"
    folder.mkdir()
    shutil.copy(full[0] / "pattern_first.csv", folder / "pattern_first.csv")
    args = [*BASE, "--sim-fast", "--out", folder, "--resume"]
    rc, _, err = run_cli(args, capsys)                                   # a fresh twin: no confirmed zero
    assert rc == 2 and "stopped at stage 2/6 (first acquisition)" in err and "--home" in err, err
    assert not (folder / "session_first.csv").exists()
    with pytest.MonkeyPatch.context() as mp:                             # Ctrl-C after the first acquisition
        mp.setattr(identifications, "identify", lambda req: (_ for _ in ()).throw(KeyboardInterrupt()))
        rc, out, err = run_cli([*args, "--home", "--confirm"], capsys)
    assert rc == 130 and "stopped at stage 3/6" in err, err
    assert read_session(folder / "session_first.csv").header.stopped is None     # homed, acquired whole, kept


def test_session_bad_input_exit_2_names_the_field(tmp_path, capsys, fast_rig):
    folder = tmp_path / "DIR"
    cases = [
        (["--sim-axes", "1,2"], "--sim-axes"),
        (["--rom", "20,abc,15,15"], "--rom"),
        (["--first-s", "40"], "--first-s"),
        (["--duration-s", "-1"], "--duration-s"),
        (["--current-limit-a", "0"], "--current-limit-a"),
        (["--current-limit-a", "9"], "--current-limit-a"),
    ]
    for extra, word in cases:
        rc, _, err = run_cli([*BASE, "--out", folder, *extra], capsys)
        assert rc == 2, (extra, err)
        assert word in err and len(err.strip().splitlines()) == 1, err
    assert not folder.exists() and not fast_rig[0]                        # nothing written, no rig opened
    folder.mkdir()
    (folder / "session_first.csv").write_text("# precious\npsi_deg,theta_deg,phi_deg\n1,2,3\n")
    rc, _, err = run_cli([*BASE, "--out", folder], capsys)
    assert rc == 2 and "--resume" in err and "session_first.csv" in err
    assert (folder / "session_first.csv").read_text().startswith("# precious")


def test_resume_with_other_options_than_the_folders_patterns_is_refused(full, tmp_path, capsys):
    """--resume continues the session it finds: other --side, --rom or budgets than its patterns were
    designed for are refused (exit 2, one line naming the pattern), nothing moved or written."""
    folder = tmp_path / "DIR"
    shutil.copytree(full[0], folder)
    (folder / "session_second.csv").unlink()
    before = sorted(p.name for p in folder.iterdir())
    for extra, what in ((["--side", "left"], "left"), (["--rom", "20,40,30,15"], "ROM 20,50,35,15"),
                        (["--first-s", "10"], "a 15 s budget")):
        args = [a for a in BASE if a not in ("--first-s", "15")] + (["--first-s", "15"] if "--first-s" not in extra else [])
        rc, _, err = run_cli([*args, *extra, "--out", folder, "--resume"], capsys)
        assert rc == 2 and "pattern_first.csv" in err and what in err and "--resume" in err, err
        assert len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in folder.iterdir()) == before


def test_resume_continues_a_session_as_it_was_started(full, tmp_path, capsys, fast_rig):
    """A two-stage folder resumed without --two-stage (now the staged default) is refused, one line
    naming its second pattern; --target-cone-deg does not apply to it."""
    folder = tmp_path / "DIR"
    shutil.copytree(full[0], folder)
    (folder / "session_second.csv").unlink()
    before = sorted(p.name for p in folder.iterdir())
    staged = [a for a in BASE if a != "--two-stage"]
    rc, _, err = run_cli([*staged, "--out", folder, "--resume"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "pattern_second.csv" in err and "two-stage session" in err and "--two-stage" in err, err
    rc, _, err = run_cli([*BASE, "--target-cone-deg", "0.1", "--out", folder, "--resume"], capsys)
    assert rc == 2 and "--target-cone-deg" in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in folder.iterdir()) == before and not fast_rig[0]


def test_the_session_limits_the_current_of_both_acquisitions():
    from ankle_ocp.app.cli import build_parser
    from ankle_ocp.app.cli_session import request
    from ankle_ocp.app.pipeline import AcquireRequest
    from ankle_ocp.app.pipeline.sessions import TwoStage
    args = build_parser("session").parse_args([*BASE, "--out", "DIR", "--current-limit-a", "0.9"])
    acquisitions = [s.request for s in TwoStage(request(args)).stages if isinstance(s.request, AcquireRequest)]
    assert [a.current_limit_a for a in acquisitions] == [0.9, 0.9]
