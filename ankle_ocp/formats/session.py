"""Session CSV (rig → identify): the reader (with clear errors), the writers (:func:`write_session`
for a whole session, :class:`SessionWriter` row by row while the rig moves), and the typed header
(:class:`SessionHeader`) of its ``#`` comment lines, parsed once.

Columns (docs/formats.md#session-csv): ``psi_deg, theta_deg, phi_deg`` required; ``px_mm, py_mm, pz_mm`` (heel
point P in A) and ``t_s`` optional; ``#`` lines are comments. A tired clinician's mistakes are
caught here with one line naming the file, row and column: misspelled or missing columns, a
duplicated header, cells that are not numbers, NaN/inf, an empty file, positions on some rows only,
and angles outside the rig's mechanical range (usually a radians/degrees mix-up).
"""
from __future__ import annotations

import csv
import difflib
import math
import re
import threading
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from ankle_ocp.errors import BadInput
from ankle_ocp.formats.csvtext import (COMPLETE_KEY, RowFile, check_separator, number_cell, numeric_table, parse_comments,
                                       read_text, split_rows)

REQUIRED = ("psi_deg", "theta_deg", "phi_deg")
POSITION = ("px_mm", "py_mm", "pz_mm")
OPTIONAL = POSITION + ("t_s",)
KNOWN = REQUIRED + OPTIONAL
#: mechanical range of each measured angle (deg): gimbals ±90 (never near gimbal lock in use),
#: platform yaw ±180 (a full turn is impossible with a foot on it)
MECHANICAL_RANGE_DEG = {"psi_deg": 60.0, "theta_deg": 60.0, "phi_deg": 90.0}

#: how a session says where its gimbals came to rest (a ``# servo_rest: ...`` comment line)
REST_KEY = "servo_rest:"
REST_COMMENT = {
    "edge-outward": "servo_rest: edge-outward (each gimbal entered its final count moving away from neutral, "
                    "from below for count 0; the firmware switches the motor off on entering it, so the gimbal "
                    "rests at that entry edge)",
    "edge-direct": "servo_rest: edge-direct (each gimbal rests at the edge of its final count on whichever side "
                   "its last move came from; the side is not recorded)",
}
#: where a gimbal rests inside its count, as a measurement model (``EncoderModel.rest``)
REST_MODELS = ("uniform", "edge-outward")
#: how a session recorded on a rig begins (``# acquired by ankle-ocp acquire on ...``)
ACQUIRED_BY = "acquired by "
#: how a session says how it was acquired (``# acquisition: continuous ...``; none: stop-and-go)
ACQUISITION_KEY = "acquisition:"
CONTINUOUS = "continuous"
STOP_AND_GO = "stop-and-go"


@dataclass(frozen=True)
class SessionHeader:
    """What a session's ``#`` comment lines say, parsed once (:meth:`parse`; ``Session.header``).

    ``fields``: every ``key: value`` line, first occurrence winning; ``lines``: every such line by
    key, as written. The typed fields are what the stages act on.
    """

    fields: dict[str, str]
    lines: dict[str, tuple[str, ...]]
    rig_id: str | None = None
    #: ``continuous`` or ``stop-and-go``
    acquisition: str = STOP_AND_GO
    #: rest model of the gimbals (one of REST_MODELS; ``uniform`` unless the session says ``edge-outward``)
    servo_rest: str = "uniform"
    #: the simulated patient (``sim_axes: TZ,TY,PZ,PY`` or ``... axes A,B,C,D ... side S``), if recorded
    sim_axes: tuple[float, float, float, float] | None = None
    side: str | None = None
    #: ``# complete: N samples`` (the writer closed the file properly after N rows), if present
    complete: int | None = None
    #: ``# stopped after ...`` (acquire stopped early), as written
    stopped: str | None = None
    #: a comment says ankle-ocp wrote the file (acquire, simulate): it should end with ``# complete:``
    ours: bool = False
    #: recorded on a rig (``# acquired by ...``, written by acquire), not simulated or made by hand
    acquired: bool = False

    @classmethod
    def parse(cls, comments: list[str] | None) -> "SessionHeader":
        comments = [c.strip() for c in comments or []]
        fields = parse_comments(comments)
        lines: dict[str, list[str]] = {}
        for c in comments:
            if ":" in c:
                lines.setdefault(c.split(":", 1)[0].strip(), []).append(c)
        acquisition, rest = STOP_AND_GO, "uniform"
        for c in comments:
            if c.startswith(ACQUISITION_KEY) and c[len(ACQUISITION_KEY):].split()[:1] == [CONTINUOUS]:
                acquisition = CONTINUOUS
            word = c[len(REST_KEY):].split()[:1] if c.startswith(REST_KEY) else []
            if word and word[0] in REST_MODELS:
                rest = word[0]
        rig_id = next((c.split(":", 1)[1].strip() for c in comments if c.startswith("rig_id:")), None)
        axes, side = _simulated_patient(fields, comments)
        done = _matches(r"^complete:\s*(\d+)\b", comments)
        stopped = next((c for c in comments if c.startswith("stopped")), None)
        return cls(fields, {k: tuple(v) for k, v in lines.items()}, rig_id, acquisition, rest, axes, side,
                    int(done[-1]) if done else None, stopped, any("ankle-ocp" in c for c in comments),
                    any(c.startswith(ACQUIRED_BY) for c in comments))

    def completeness(self, n: int) -> list[str]:
        """Warnings about a recording that may not be whole (docs/formats.md#all-csv-files): marked
        stopped, or written by ankle-ocp (a comment says so) without its ``# complete:`` line."""
        out = []
        if self.stopped:
            out.append(f"the acquisition was stopped early ('# {self.stopped}')")
        if self.complete is None and (self.ours or self.stopped):
            out.append("no '# complete: N samples' line at the end: the recording may have been cut off "
                       "(process killed, disk full) or written by another tool")
        elif self.complete is not None and self.complete != n:
            out.append(f"'# complete: {self.complete} samples' but {n} rows were read")
        return out

    def values(self, key: str) -> list[str]:
        """Every value recorded under ``key``, without a trailing parenthesised note."""
        return [c.split(":", 1)[1].split("(")[0].strip() for c in self.lines.get(key, ())]


def _matches(pattern: str, comments: list[str]) -> list[str]:
    """The first group of ``pattern`` in each comment line where it occurs, in order."""
    return [m.group(1) for m in (re.search(pattern, c) for c in comments) if m]


def _simulated_patient(fields: dict[str, str], comments: list[str]):
    text = fields.get("sim_axes")
    if text is None:
        text = next(iter(_matches(r"\baxes\s+([-0-9.eE]+(?:,[-0-9.eE]+){3})", comments)), None)
    axes = None
    if text is not None:
        try:
            vals = tuple(float(v) for v in re.split(r"[,\s]+", text.strip())[:4])
        except ValueError:
            vals = ()
        if len(vals) == 4 and all(math.isfinite(v) for v in vals):
            axes = vals
    side = fields.get("side")
    if side is None:
        side = (_matches(r"\bside\s+(left|right)\b", comments) or [None])[-1]
    return axes, side


@dataclass
class Session:
    """Measured samples: gimbal angles, platform yaw, optionally heel positions and times."""

    psi_deg: np.ndarray
    theta_deg: np.ndarray
    phi_deg: np.ndarray
    heel_mm: np.ndarray | None = None  # (n, 3)
    t_s: np.ndarray | None = None
    source: str = "session"
    comments: list[str] = field(default_factory=list)
    line_numbers: list[int] | None = None   #: file line of each row (read_session), for messages
    #: what the reader tolerated but the user should hear (a trailing partial row skipped)
    warnings: list[str] = field(default_factory=list)
    #: index of the acquisition each row came from (:func:`combine_sessions`); ``None``: one acquisition.
    #: Each acquisition gets its own gimbal rest offsets (the coast differs between runs of the rig).
    group: np.ndarray | None = None

    @cached_property
    def header(self) -> SessionHeader:
        """The comment lines, parsed (once)."""
        return SessionHeader.parse(self.comments)

    @property
    def n(self) -> int:
        return int(len(self.psi_deg))

    @property
    def has_positions(self) -> bool:
        return self.heel_mm is not None

    def angles_rad(self) -> np.ndarray:
        """(n, 3) array of (ψ, θ, φ) in radians."""
        return np.radians(np.column_stack([self.psi_deg, self.theta_deg, self.phi_deg]))


def combine_sessions(sessions: list[Session], names: list[str] | None = None) -> Session:
    """One session from several acquisitions of the same foot on the same rig (the two stages of a
    sequential design), each row tagged with its acquisition (``group``) so identification can give
    every acquisition its own rest offsets. Refuses (:class:`BadInput`, naming the file) sessions
    from different rigs, with different rest models, with heel positions in some only, or
    continuous ones (identify those one at a time)."""
    if len(sessions) == 1:
        return sessions[0]
    names = names or [s.source for s in sessions]

    ref = sessions[0]
    for s, name in zip(sessions, names):
        if s.header.acquisition == CONTINUOUS:
            raise BadInput("a continuous session cannot be combined with others; identify it on its own", file=name)
        for key, what in (("rig_id", "rig"), ("servo_rest", "servo rest model (acquire --approach)")):
            if s.header.values(key) != ref.header.values(key):
                raise BadInput(f"recorded with a different {what} than {names[0]} "
                               f"({'; '.join(s.header.lines.get(key, ())) or 'none'} vs "
                               f"{'; '.join(ref.header.lines.get(key, ())) or 'none'}); "
                               "only acquisitions of one foot on one rig can be identified together", file=name)
        if s.has_positions != ref.has_positions:
            raise BadInput(f"heel positions in {'this file' if s.has_positions else names[0]} only; give "
                           "position columns in every session or in none", file=name)
    for k, (s, name) in enumerate(zip(sessions, names)):
        for e, name_e in zip(sessions[:k], names[:k]):
            if s.n == e.n and all(np.array_equal(getattr(s, f), getattr(e, f))
                                  for f in ("psi_deg", "theta_deg", "phi_deg")):
                raise BadInput(f"the same acquisition as {name_e} (every reading identical): given twice, it would "
                               "count its samples twice", file=name)
    t = None
    if all(s.t_s is not None for s in sessions):
        parts, t0 = [], 0.0
        for s in sessions:
            parts.append(s.t_s - s.t_s[0] + t0)
            t0 = parts[-1][-1] + 1.0
        t = np.concatenate(parts)
    comments = list(ref.comments) + [f"combined: acquisition {k} = {name} ({s.n} rows)"
                                     for k, (s, name) in enumerate(zip(sessions, names))]
    return Session(np.concatenate([s.psi_deg for s in sessions]), np.concatenate([s.theta_deg for s in sessions]),
                   np.concatenate([s.phi_deg for s in sessions]),
                   np.vstack([s.heel_mm for s in sessions]) if ref.has_positions else None, t,
                   source=" + ".join(names), comments=comments,
                   group=np.concatenate([np.full(s.n, k) for k, s in enumerate(sessions)]))


def write_session(session: Session, path: str | Path, comments: list[str] | None = None) -> None:
    """Write a session CSV (comments first, then the header and one row per sample)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = list(REQUIRED)
    data = [session.psi_deg, session.theta_deg, session.phi_deg]
    if session.heel_mm is not None:
        cols += list(POSITION)
        data += [session.heel_mm[:, 0], session.heel_mm[:, 1], session.heel_mm[:, 2]]
    if session.t_s is not None:
        cols.append("t_s")
        data.append(session.t_s)
    with open(path, "w", newline="") as f:
        for c in comments or session.comments:
            if not c.startswith(COMPLETE_KEY):
                f.write(f"# {c}\n")
        w = csv.writer(f)
        w.writerow(cols)
        for row in zip(*data):
            w.writerow([f"{x:.6f}" for x in row])
        f.write(f"# {COMPLETE_KEY} {session.n} samples\n")


class SessionWriter:
    """The session CSV, written row by row while the rig moves.

    Rows go to the OS at once, whole (:class:`~ankle_ocp.formats.csvtext.RowFile`: a crash of this
    process or a full disk loses none already written, and never leaves half a row), and to the
    disk from a background thread. Why not fsync in line: an fsync can take hundreds of
    milliseconds while the disk is busy (ext4 commits other files' pending data with its journal,
    e.g. right after a large install), and the control loop waiting for it sends no frame
    meanwhile; past the firmware's 200 ms communication watchdog the motors are cut
    mid-acquisition. :meth:`close` writes ``# complete: N samples`` and waits for the last fsync.
    A write that fails raises :class:`~ankle_ocp.errors.RecordingFailed` once (the caller soft-stops)."""

    def __init__(self, path: Path, comments: list[str]):
        self.path = path
        self._f = RowFile(path, "session")
        self._want = threading.Event()
        self._closing = False
        self._f.write("".join(f"# {c}\n" for c in comments) + "psi_deg,theta_deg,phi_deg,t_s\n")
        self._syncer = threading.Thread(target=self._sync_loop, name="session-fsync", daemon=True)
        self._syncer.start()
        self._want.set()

    def _sync_loop(self) -> None:
        while True:
            self._want.wait()
            self._want.clear()
            if self._closing:
                return
            self._f.fsync()

    def _sync(self) -> None:
        """To the OS now, to the disk soon (the syncer thread)."""
        self._f.flush()
        self._want.set()

    def sample(self, psi: float, theta: float, phi: float, t: float, sync: bool = True) -> None:
        """Append one row; on its way to the disk unless ``sync=False`` (then :meth:`flush`)."""
        self._f.write(f"{psi:.6f},{theta:.6f},{phi:.6f},{t:.6f}\n", now=False, rows=1)
        if sync:
            self._sync()

    def flush(self, sync: bool = False) -> None:
        """Hand the rows written so far to the OS (a crash of this process loses none), and send
        them on to the disk with ``sync``."""
        if sync:
            self._sync()
        else:
            self._f.flush()

    @property
    def rows(self) -> int:
        return self._f.rows

    def comment(self, text: str) -> None:
        self._f.write(f"# {text}\n", quiet=True)
        self._want.set()

    def close(self) -> None:
        """Mark complete, wait for the syncer, fsync what is left and close (after the motion)."""
        if self._f.closed:
            return
        self._closing = True
        self._want.set()
        self._syncer.join()
        self._f.flush(quiet=True)
        self._f.close(f"# {COMPLETE_KEY} {self.rows} samples\n")


def _suggest(name: str) -> str:
    close = difflib.get_close_matches(name, KNOWN, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def read_session(path: str | Path) -> Session:
    """Read and validate a session CSV; raise :class:`BadInput` naming the row/column at fault.

    A well-formed file is parsed as one array (:func:`~ankle_ocp.formats.csvtext.numeric_table`);
    anything else is read row by row, so the message names the first row and column at fault."""
    path = Path(path)
    src = str(path)
    text = read_text(path, "session CSV")
    table = numeric_table(text)
    if table is not None:
        comments, (header_line, header), line_numbers, values = table
        header = [h.strip() for h in header]
        _check_header(header, header_line, src)
        cols = {h: values[:, i] for i, h in enumerate(header)}
        if all(np.all(np.abs(cols[h]) <= lim) for h, lim in MECHANICAL_RANGE_DEG.items()):
            heel = np.column_stack([cols[p] for p in POSITION]) if POSITION[0] in cols else None
            return Session(cols["psi_deg"].copy(), cols["theta_deg"].copy(), cols["phi_deg"].copy(), heel,
                           cols["t_s"].copy() if "t_s" in cols else None, source=src, comments=comments,
                           line_numbers=line_numbers)
    return _read_rows(text, src)


def _check_header(header: list[str], header_line: int, src: str) -> None:
    check_separator(header, src, f"line {header_line}")
    seen: set[str] = set()
    for h in header:
        if h in seen:
            raise BadInput(f"column {h!r} appears twice in the header", file=src, where=f"line {header_line}")
        seen.add(h)
        if h not in KNOWN:
            raise BadInput(f"unknown column {h!r}{_suggest(h)}; expected {', '.join(REQUIRED)} and optionally {', '.join(OPTIONAL)}",
                           file=src, where=f"line {header_line}")
    for r in REQUIRED:
        if r not in header:
            raise BadInput(f"missing required column {r!r}; the header has {', '.join(header)}", file=src, where=f"line {header_line}")
    pos_present = [p for p in POSITION if p in header]
    if pos_present and len(pos_present) != 3:
        missing = [p for p in POSITION if p not in header]
        raise BadInput(f"position columns need all of px_mm, py_mm, pz_mm; missing {', '.join(missing)}", file=src, where=f"line {header_line}")


def _read_rows(text: str, src: str) -> Session:
    """The row-by-row reader: every check, with the line and column of the first failure."""
    comments, rows = split_rows(text)
    if not rows:
        raise BadInput("empty file: expected a header row with psi_deg, theta_deg, phi_deg and one row per sample", file=src)

    header_line, header = rows[0]
    header = [h.strip() for h in header]
    _check_header(header, header_line, src)
    pos_present = [p for p in POSITION if p in header]

    body = rows[1:]
    warnings = []
    text_lines = text.splitlines()
    if body and not text.endswith(("\n", "\r")) and body[-1][0] == len(text_lines):
        last_no, last = body[-1]
        try:
            if len(last) != len(header):
                raise BadInput("short")
            for c in last:
                if c.strip():
                    float(c)
        except (BadInput, ValueError):
            body = body[:-1]                  # cut off mid-row (a crash or a full disk): the rows before are whole
            warnings.append(f"line {last_no}: skipped a partial last row ({','.join(last)!r}; the recording was "
                            "cut off mid-row)")
    if not body:
        raise BadInput("no samples after the header", file=src)
    idx = {h: i for i, h in enumerate(header)}
    values = {h: [] for h in header}
    pos_rows = 0
    for lineno, cells in body:
        cells = [c.strip() for c in cells]
        if cells == header:
            raise BadInput("the header row is repeated (two files pasted together?)", file=src, where=f"line {lineno}")
        if len(cells) != len(header):
            raise BadInput(f"expected {len(header)} cells ({', '.join(header)}), found {len(cells)}", file=src, where=f"line {lineno}")
        row_has_pos = None
        for h in header:
            cell = cells[idx[h]]
            if h in POSITION:
                has = cell != ""
                if row_has_pos is None:
                    row_has_pos = has
                elif row_has_pos != has:
                    raise BadInput("px_mm, py_mm, pz_mm must be all given or all empty", file=src, where=f"line {lineno}, column {h}")
                if not has:
                    values[h].append(math.nan)
                    continue
            v = number_cell(cell, src, f"line {lineno}, column {h}")
            lim = MECHANICAL_RANGE_DEG.get(h)
            if lim is not None and abs(v) > lim:
                hint = " (a value in radians mixed with degrees? or a raw encoder count?)"
                raise BadInput(f"{v:g} deg is outside the rig's mechanical range of ±{lim:g} deg{hint}", file=src, where=f"line {lineno}, column {h}")
            values[h].append(v)
        if row_has_pos:
            pos_rows += 1
    n = len(body)
    heel = None
    if pos_present:
        if 0 < pos_rows < n:
            first_missing = next(ln for (ln, c), v in zip(body, values["px_mm"]) if math.isnan(v))
            raise BadInput(f"position columns are filled on {pos_rows} of {n} rows only; give them on every row or on none",
                           file=src, where=f"line {first_missing}")
        if pos_rows == n:
            heel = np.column_stack([values[p] for p in POSITION]).astype(float)
    t = np.array(values["t_s"], float) if "t_s" in header else None
    return Session(np.array(values["psi_deg"], float), np.array(values["theta_deg"], float),
                   np.array(values["phi_deg"], float), heel, t, source=src, comments=comments,
                   line_numbers=[ln for ln, _ in body], warnings=warnings)
