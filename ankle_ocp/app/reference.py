"""The command reference (``docs/commands.md``), generated from the parsers themselves.

``python -m ankle_ocp.app.reference > docs/commands.md`` (or ``make docs``) writes it; a test
checks that the file in the repository is what the parsers say today, so the reference cannot
drift from ``--help``.
"""
from __future__ import annotations

import argparse
import functools
import sys

from ankle_ocp.app.cli import build_parser

#: the width the help texts are wrapped to (fixed, so the file does not depend on the terminal)
WIDTH = 100

HEAD = """\
# Command reference

Generated from the command's own parsers (`make docs`); `ankle-ocp COMMAND --help` prints the
same. The file formats are in [formats.md](formats.md).
"""


def _fixed_width(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.formatter_class = functools.partial(parser.formatter_class, width=WIDTH)
    return parser


def _subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.ArgumentParser]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return list(action.choices.items())
    return []


def reference() -> str:
    """The whole reference as Markdown: the top-level help, then each command's help."""
    parser = _fixed_width(build_parser())
    parts = [HEAD, "```", parser.format_help().rstrip(), "```"]
    for name, sub in _subcommands(parser):
        parts += ["", f"## {name}", "", "```", _fixed_width(sub).format_help().rstrip(), "```"]
    return "\n".join(parts) + "\n"


if __name__ == "__main__":
    sys.stdout.write(reference())
