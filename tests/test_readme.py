"""The README a newcomer reads in two minutes: short, its links alive, nothing cited outside the repository."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_is_short_and_opens_with_the_two_commands():
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 200
    first_screen = "\n".join(lines[:20])
    assert "make demo" in first_screen and "make test" in first_screen


def test_every_link_of_the_readme_and_the_docs_exists():
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", doc.read_text()):
            assert (doc.parent / target).exists(), f"{doc.name} links to {target}, which is not there"


def test_nothing_in_the_product_cites_a_file_outside_the_repository():
    for path in [*ROOT.glob("ankle_ocp/**/*.py"), *ROOT.glob("identification/*.py"), *ROOT.glob("trajectories/*.py"),
                 *ROOT.glob("hil/**/*.py"), ROOT / "README.md", *ROOT.glob("docs/*.md")]:
        assert "interfaces.md" not in path.read_text(), path


def test_every_test_docs_safety_names_exists():
    """A hazard's row names its tests: each ``tests/...py::name`` (and ``::name`` after it, the same
    file) is a test function in that file, so a renamed test cannot leave a hazard pointing at nothing."""
    text = (ROOT / "docs" / "safety.md").read_text()
    missing = []
    for row in text.splitlines():
        path = None
        for m in re.finditer(r"`(tests/[\w/]+\.py)?::(\w+)", row):
            path = m.group(1) or path
            if path is not None and f"def {m.group(2)}(" not in (ROOT / path).read_text():
                missing.append(f"{path}::{m.group(2)}")
    assert not missing, missing
