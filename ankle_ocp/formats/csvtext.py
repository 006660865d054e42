"""Reading the project's CSV files (session, plan, run log) with the same clear errors.

Each stage validates its own columns; what they share is here: a missing or unreadable file is
bad input naming the file, ``#`` lines are comments, blank lines are skipped, and every row keeps
its line number so a message can point at it.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

from ankle_ocp.errors import BadInput


def read_text(path: str | Path, what: str) -> str:
    """The file's text (UTF-8, a BOM tolerated); :class:`BadInput` naming the file otherwise."""
    src = str(path)
    try:
        return Path(path).read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise BadInput("no such file", file=src) from None
    except (IsADirectoryError, PermissionError) as exc:
        raise BadInput(f"cannot read {what} ({exc.__class__.__name__})", file=src) from None
    except UnicodeDecodeError:
        raise BadInput(f"not a text file (cannot decode as UTF-8): expected a {what}", file=src) from None


def number_cell(cell: str, file: str, where: str) -> float:
    """A numeric cell → float; :class:`BadInput` naming the file and the line/column otherwise
    (not a number, or NaN/inf)."""
    try:
        v = float(cell)
    except ValueError:
        raise BadInput(f"expected a number, found {cell!r}", file=file, where=where) from None
    if not math.isfinite(v):
        raise BadInput(f"expected a finite number, found {cell!r}", file=file, where=where)
    return v


def header_row(rows: list[tuple[int, list[str]]], required, file: str, what: str, *, at_least: bool = True,
               row_word: str = "line") -> tuple[int, list[str]]:
    """The header of ``rows`` (line number, stripped cells): :class:`BadInput` naming the file if
    there is none or a ``required`` column is missing."""
    expected = ", ".join(required)
    if not rows:
        raise BadInput(f"empty {what} (expected a header row with {expected})", file=file)
    hline, header = rows[0][0], [h.strip() for h in rows[0][1]]
    missing = [c for c in required if c not in header]
    if missing:
        raise BadInput(f"missing column {missing[0]!r} (expected {'at least ' if at_least else ''}{expected})",
                       file=file, where=f"{row_word} {hline}")
    return hline, header


def split_rows(text: str) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """``#`` comment lines (without the ``#``) and the CSV rows as (line number, cells)."""
    comments: list[str] = []
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            comments.append(s[1:].strip())
            continue
        rows.append((lineno, next(csv.reader([line]))))
    return comments, rows


def parse_comments(comments: list[str]) -> dict[str, str]:
    """``# key: value`` comment lines → dict (first occurrence wins)."""
    out: dict[str, str] = {}
    for c in comments:
        if ":" in c:
            k, v = c.split(":", 1)
            k = k.strip()
            if k and " " not in k and k not in out:
                out[k] = v.strip()
    return out
