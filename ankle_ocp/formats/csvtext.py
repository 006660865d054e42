"""Reading the project's CSV files (session, plan, run log) with the same clear errors.

Each stage validates its own columns; what they share is here: a missing or unreadable file is
bad input naming the file, ``#`` lines are comments, blank lines are skipped, and every row keeps
its line number so a message can point at it.
"""
from __future__ import annotations

import csv
import difflib
import errno
import math
import os
import re
from pathlib import Path

import numpy as np

from ankle_ocp.errors import BadInput, RecordingFailed

#: how :class:`RowFile` hands bytes to the OS (a test hook: tests simulate a full disk through it)
os_write = os.write
#: the last line of a session or run log closed properly (docs/formats.md#all-csv-files)
COMPLETE_KEY = "complete:"


def read_text(path: str | Path, what: str) -> str:
    """The file's text (UTF-8, a BOM tolerated); :class:`BadInput` naming the file otherwise."""
    src = str(path)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise BadInput("no such file", file=src) from None
    except IsADirectoryError:
        raise BadInput(f"is a directory, expected a {what} file", file=src) from None
    except OSError as exc:
        raise BadInput(f"cannot read {what} ({exc.strerror or exc.__class__.__name__})", file=src) from None
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        raise BadInput(f"UTF-16 text: expected a {what} in UTF-8 (save it as 'CSV UTF-8')", file=src)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise BadInput(f"not UTF-8 text (byte 0x{data[exc.start]:02x} cannot be decoded; Latin-1 or a binary file?): "
                       f"expected a {what} in UTF-8", file=src, where=f"line {line}") from None


def check_separator(header: list[str], file: str, where: str) -> None:
    """A header separated by ``;`` or tabs (a spreadsheet's export in some locales) is bad input saying so."""
    if len(header) == 1:
        for sep, name in ((";", "';'"), ("\t", "tabs")):
            if sep in header[0]:
                raise BadInput(f"the columns are separated by {name}, not commas (a spreadsheet export?): save it as "
                               "CSV with ',' separators and '.' decimals", file=file, where=where)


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
    check_separator(header, file, f"{row_word} {hline}")
    missing = [c for c in required if c not in header]
    if missing:
        near = difflib.get_close_matches(missing[0], [h for h in header if h not in required], n=1, cutoff=0.6)
        hint = f"; is {near[0]!r} meant to be {missing[0]!r}?" if near else ""
        raise BadInput(f"missing column {missing[0]!r} (expected {'at least ' if at_least else ''}{expected}){hint}",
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


#: line breaks of ``str.splitlines`` other than ``\n``: a text with any of them is read row by row
_OTHER_LINE_BREAKS = "\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"
#: the start of a line that may be blank or a comment (whitespace or ``#`` first)
_ODD_LINE = re.compile(r"\n(?=[#\s])")


def numeric_table(text: str) -> tuple[list[str], tuple[int, list[str]], list[int], np.ndarray] | None:
    """The common case of :func:`split_rows` parsed as one array: ``#`` comments, the header (line
    number, cells), the line number of each data row, and the rows as an (n, columns) float array,
    parsed by numpy's C reader. ``None`` when anything is unusual (a cell that is not a finite
    number, a row of another length, quotes, no final newline, no data row): the caller then
    reads row by row, which names the row and field at fault."""
    if "\r\n" in text:
        text = text.replace("\r\n", "\n")
    if not text.endswith("\n") or any(c in text for c in _OTHER_LINE_BREAKS):
        return None
    lines = text.split("\n")
    lines.pop()                                   # the empty piece after the final newline
    # lines that may be blank or comments (few): their indices, by counting newlines up to each
    odd = [0] if not lines[0] or lines[0][0] == "#" or lines[0][0].isspace() else []
    pos, line = 0, 0
    for m in _ODD_LINE.finditer(text):
        line += text.count("\n", pos, m.start() + 1)
        pos = m.start() + 1
        odd.append(line)
    comments: list[str] = []
    skip: list[int] = []
    for i in odd:
        s = lines[i].strip()
        if not s or s.startswith("#"):
            skip.append(i)
            if s:
                comments.append(s[1:].strip())
    keep = np.delete(np.arange(len(lines)), skip)
    if len(keep) < 2:
        return None
    head, body = int(keep[0]), keep[1:]
    last = int(body[-1])
    rows = lines[head + 1:last + 1] if last - head == len(body) else [lines[i] for i in body.tolist()]
    try:
        values = np.loadtxt(rows, delimiter=",", comments=None, dtype=float, ndmin=2)
    except ValueError:
        return None
    header = next(csv.reader([lines[head]]))
    if values.shape != (len(rows), len(header)) or not np.all(np.isfinite(values)):
        return None
    return comments, (head + 1, header), (body + 1).tolist(), values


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


class RowFile:
    """A recorded CSV (session, run log) written whole rows at a time.

    :meth:`write` queues text made of whole lines; :meth:`flush` hands it to the OS in one go. If
    that fails (a full disk, any I/O error) the file is cut back to the last whole line written
    before, so a row is either there or not; the failure is kept in :attr:`failed`
    (:class:`~ankle_ocp.errors.RecordingFailed`, raised once unless ``quiet``) and every later
    write is a no-op. A file nothing could be written to is removed (no empty file is left)."""

    def __init__(self, path: str | Path, what: str):
        self.path, self.what = Path(path), what
        self.failed: RecordingFailed | None = None
        self._pending: list[str] = []
        self._pending_rows = 0
        self._size = 0
        self.rows = 0               #: data rows handed to the OS
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise RecordingFailed(f"cannot create the {what} {self.path} ({exc.strerror or exc})") from None

    def write(self, text: str, now: bool = True, quiet: bool = False, rows: int = 0) -> bool:
        """Queue ``text`` (whole lines, ``rows`` of them data rows); hand it to the OS at once with
        ``now``. False once failed."""
        if self.failed is not None or self._fd is None:
            return False
        self._pending.append(text)
        self._pending_rows += rows
        return self.flush(quiet) if now else True

    def flush(self, quiet: bool = False) -> bool:
        if self.failed is not None or self._fd is None:
            return False
        data = "".join(self._pending).encode("utf-8")
        self._pending.clear()
        n_rows, self._pending_rows = self._pending_rows, 0
        done = 0
        try:
            while done < len(data):
                k = os_write(self._fd, data[done:])
                if k <= 0:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                done += k
        except OSError as exc:
            try:
                os.ftruncate(self._fd, self._size)      # no partial row
            except OSError:
                pass
            kept = "nothing was written" if self._size == 0 else "every whole row written before is kept"
            self.failed = RecordingFailed(f"cannot write the {self.what} {self.path} ({exc.strerror or exc}); {kept}")
            if self._size == 0:
                self._discard()
            if not quiet:
                raise self.failed from None
            return False
        self._size += len(data)
        self.rows += n_rows
        return True

    def fsync(self) -> None:
        try:
            if self._fd is not None:
                os.fsync(self._fd)
        except OSError:
            pass

    def _discard(self) -> None:
        try:
            if self._fd is not None:
                os.close(self._fd)
            self._fd = None
            self.path.unlink()
        except OSError:
            pass

    def close(self, marker: str | None = None) -> None:
        """Write ``marker`` (a final comment line), flush, fsync and close; never raises."""
        if self._fd is None:
            return
        if marker:
            self.write(marker, now=False, quiet=True)
        self.flush(quiet=True)
        if self._fd is None:
            return
        self.fsync()
        try:
            os.close(self._fd)
        except OSError:
            pass
        self._fd = None

    @property
    def closed(self) -> bool:
        return self._fd is None
