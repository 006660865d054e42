"""``ankle-ocp --help`` opens with the clinician's workflow, and that workflow, typed as the help
shows it (with ``--rig sim`` and what the help says to add on the digital twin), succeeds step by
step and leaves a patient's session folder."""
from __future__ import annotations

import re

from ankle_ocp.app.cli import build_parser
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from tests.conftest import run_cli


def _help() -> str:
    return build_parser().format_help()


def _workflow(text: str) -> list[list[str]]:
    """The numbered steps of the help: the command words of each (before the column of notes)."""
    steps = re.findall(r"^\s+(\d)\. (ankle-ocp .+?)\s{2,}", text, flags=re.M)
    assert [int(n) for n, _ in steps] == [1, 2, 3, 4, 5], steps
    return [cmd.split() for _, cmd in steps]


def _twin_additions(text: str) -> tuple[str, dict[str, list[str]]]:
    """What the help says to give on the digital twin: the --rig value, and the options per command."""
    m = re.search(r"On the digital twin: --rig (\S+?); add (.+?)\s*\(", " ".join(text.split()))
    assert m, text
    extra: dict[str, list[str]] = {}
    for part in m.group(2).split(", "):
        flags, names = part.split(" to ")
        for name in names.split(" and "):
            extra[name.strip()] = flags.split()
    return m.group(1), extra


def test_help_opens_with_the_clinicians_workflow():
    text = _help()
    head = text.split("positional arguments")[0]
    assert [w[1] for w in _workflow(head)] == ["home", "session", "plan", "run", "report"]
    listed = re.findall(r"^    (\S+)\s", text.split("positional arguments")[1], flags=re.M)
    assert listed[:5] == ["home", "session", "plan", "run", "report"]


def test_the_help_workflow_typed_on_the_twin_succeeds(tmp_path, capsys):
    text = _help()
    rig, extra = _twin_additions(text)
    assert rig == "sim" and set(extra) == {"home", "session", "run"}
    folder = tmp_path / "DIR"
    for words in _workflow(text):
        args = [str(folder) if w == "DIR" else rig if w == "/dev/ttyACM0" else w for w in words[1:]]
        args += extra.get(args[0], [])
        rc, out, err = run_cli(args, capsys)
        assert rc == 0, (args, err)
    for name in ("pattern_first.csv", "session_second.csv", "model.json", "plan.csv", "run_log.csv", "report.html"):
        assert (folder / name).is_file(), name
    assert "run completed" in out or (folder / "run_log.csv").read_text().count("run completed") == 1
    m, truth = PatientModel.load(folder / "model.json"), PatientModel(10, 79, 42, 22)   # the twin's default foot
    assert axis_angle_between_deg(m.ttj_axis(), truth.ttj_axis()) < max(1.0, m.ttj_ci95_deg)
    assert axis_angle_between_deg(m.stj_axis(), truth.stj_axis()) < max(1.5, m.stj_ci95_deg)
