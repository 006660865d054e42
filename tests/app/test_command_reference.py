"""docs/commands.md is what the parsers say today."""
from pathlib import Path

from ankle_ocp.app.reference import reference

DOC = Path(__file__).resolve().parents[2] / "docs" / "commands.md"


def test_the_command_reference_is_current():
    assert DOC.read_text() == reference(), "docs/commands.md is out of date: run `make docs` and commit it"


def test_every_command_has_its_section():
    text = DOC.read_text()
    for name in ("home", "session", "plan", "run", "report", "identify", "design", "acquire", "study"):
        assert f"\n## {name}\n" in text
