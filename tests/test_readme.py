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
