"""Run log CSV (run → analysis): the one writer (as the run goes), the one reader, and the run's statistics.

Columns (docs/formats.md#run-log; the first seven are required)::

    t_s, psi_cmd_deg, theta_cmd_deg, psi_deg, theta_deg, phi_deg, fault,
    phase, plan_t_s, segment, psi_fw_cmd_deg, theta_fw_cmd_deg, duty_psi, duty_theta,
    tracking_err_deg, enabled, telemetry_age_s, current_psi_a, current_theta_a

One row per control period (the rig's stream rate). ``t_s`` is host time since the log was opened;
``psi_cmd_deg``/``theta_cmd_deg`` the setpoint the host sent in that period; ``psi_deg``,
``theta_deg``, ``phi_deg`` the latest encoder readings; ``psi_fw_cmd_deg``/``theta_fw_cmd_deg`` the
firmware's interpolated command in the same telemetry frame; ``tracking_err_deg`` =
hypot(ψ − ψ_fw, θ − θ_fw) (the servo's tracking error at that instant); ``current_psi_a``,
``current_theta_a`` each motor's current as the firmware measured it (A, ≥ 0; empty in a log
written before protocol 3, which the reader accepts); ``fault`` the latched fault bits; ``phase`` is ``approach`` (jerk-limited move to the plan's start), ``plan``, ``stop`` (soft
stop) or ``park`` (the slow return to neutral after a stop), with ``plan_t_s``/``segment`` from
the plan during ``plan``. Lines starting with ``#`` are comments (plan, rig, model, the envelope
used, and the end-of-run summary), and a properly closed log ends with
``# complete: N rows``; the writer's ``# started: <UTC time>`` (ISO 8601) says when the log was
opened (another run's log has another start; an edited log keeps its own). Every row goes to the OS whole as it is logged, so a crash of this process
loses none, and a full disk keeps every row before it (:class:`~ankle_ocp.formats.csvtext.RowFile`).

Off-axis analysis (:func:`off_axis`): the foot orientation the encoders saw is
``R = Rz(ψ)·Rx(θ)·Ry(φ)`` (paper; the foot is strapped to the platform, neutral = identity). For
samples of a ``dfpf`` segment the intended motion is a rotation about the model's TTJ axis T only,
for ``inev`` about the STJ axis S only (α held at neutral, so S is in A). Each R is split into a
twist about the intended axis and a swing about an axis perpendicular to it (swing-twist
decomposition of the quaternion); the swing angle is the rotation *not* about the intended axis.
"""
from __future__ import annotations

import datetime as dt
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from ankle_ocp.errors import BadInput
from ankle_ocp.faults import FAULT_NAMES, fault_names
from ankle_ocp.formats.csvtext import COMPLETE_KEY, RowFile, header_row, number_cell, read_text, split_rows
from ankle_ocp.formats.session import ACQUISITION_KEY, CONTINUOUS, Session

REQUIRED_COLUMNS = ("t_s", "psi_cmd_deg", "theta_cmd_deg", "psi_deg", "theta_deg", "phi_deg", "fault")
COLUMNS = REQUIRED_COLUMNS + ("phase", "plan_t_s", "segment", "psi_fw_cmd_deg", "theta_fw_cmd_deg",
                              "duty_psi", "duty_theta", "tracking_err_deg", "enabled", "telemetry_age_s",
                              "current_psi_a", "current_theta_a")
_TEXT = {"phase", "segment"}
_FMT = {"t_s": "{:.4f}", "plan_t_s": "{:.4f}", "fault": "{:d}", "enabled": "{:d}", "telemetry_age_s": "{:.4f}",
        "duty_psi": "{:.4f}", "duty_theta": "{:.4f}", "current_psi_a": "{:.3f}", "current_theta_a": "{:.3f}"}
#: ``# started: <UTC time, ISO 8601>``: when the writer opened the log
STARTED_KEY = "started:"
#: segment kinds whose intended motion is about one model axis
SINGLE_AXIS_KINDS = ("dfpf", "inev")


#: the run log's (and the session's) comment with this session's current limits
CURRENT_LIMIT_KEY = "current limit:"


def current_limit_comment(limit_a) -> str:
    """``current limit: psi 0.80 A, theta 0.80 A (...)``: the limits sent with the bounds."""
    return (f"{CURRENT_LIMIT_KEY} psi {float(limit_a[0]):.2f} A, theta {float(limit_a[1]):.2f} A (the firmware backs a "
            "gimbal off above it)")


def current_limit_a(comments) -> tuple[float, float] | None:
    """The limits of :func:`current_limit_comment` in a log's comments, or None (an older log)."""
    for c in comments:
        if c.startswith(CURRENT_LIMIT_KEY):
            try:
                words = c[len(CURRENT_LIMIT_KEY):].replace(",", " ").split()
                return float(words[words.index("psi") + 1]), float(words[words.index("theta") + 1])
            except (ValueError, IndexError):
                return None
    return None


class RunLogWriter:
    """Append rows to a run log, each handed to the OS as it comes (``flush_s`` is kept for callers
    that pass it; a write per control period costs microseconds).

    Whole rows only (:class:`~ankle_ocp.formats.csvtext.RowFile`): a full disk or any I/O error
    keeps every row written before it, whole, raises :class:`~ankle_ocp.errors.RecordingFailed`
    once, and makes later writes no-ops (the run soft-stops meanwhile). :meth:`close` ends the file
    with ``# complete: N rows`` (docs/formats.md#all-csv-files) and fsyncs it."""

    def __init__(self, path: str | Path, comments: Iterable[str] = (), flush_s: float = 0.5,
                 clock: Callable[[], float] = time.monotonic):
        self.path = Path(path)
        self._f = RowFile(self.path, "run log")
        started = dt.datetime.now(dt.timezone.utc).isoformat(timespec="microseconds")
        self._f.write("".join(f"# {c}\n" for c in [*comments, f"{STARTED_KEY} {started}"]) + ",".join(COLUMNS) + "\n",
                      now=True)
        self.flush_s = flush_s
        self._clock = clock
        self._last_flush = time.monotonic()
    @property
    def rows(self) -> int:
        return self._f.rows

    @property
    def failed(self) -> BaseException | None:
        return self._f.failed

    def row(self, values: dict) -> None:
        cells = []
        for c in COLUMNS:
            v = values.get(c)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                cells.append("")
            elif c in _TEXT:
                cells.append(str(v))
            else:
                fmt = _FMT.get(c, "{:.5f}")
                cells.append(fmt.format(int(v) if fmt == "{:d}" else float(v)))
        self._f.write(",".join(cells) + "\n", now=True, rows=1)   # to the OS at once: one small write

    def comment(self, text: str) -> None:
        self._f.write("".join(f"# {line}\n" for line in str(text).splitlines()), now=False, quiet=True)

    def flush(self) -> None:
        self._f.flush(quiet=True)
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """End with ``# complete: N rows``, fsync and close (never raises: the run is over)."""
        self._f.flush(quiet=True)
        self._f.close(f"# complete: {self.rows} rows\n")

    def __enter__(self) -> "RunLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class RunLog:
    """A run log read back (docs/formats.md#run-log): at least the required columns, validated."""

    t_s: np.ndarray
    psi_cmd_deg: np.ndarray
    theta_cmd_deg: np.ndarray
    psi_deg: np.ndarray
    theta_deg: np.ndarray
    phi_deg: np.ndarray
    fault: np.ndarray                     #: int fault bits per row (0 = none)
    fault_text: list[str]                 #: the fault cell as written
    columns: dict[str, list[str]] = field(default_factory=dict)  #: every column, raw text
    comments: list[str] = field(default_factory=list)
    source: str = "run_log.csv"
    #: what the reader tolerated but the user should hear (a partial last row skipped)
    warnings: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def started(self) -> dt.datetime | None:
        """When the writer opened the log (its ``started:`` comment); None for a log without one."""
        for c in self.comments:
            if c.startswith(STARTED_KEY):
                try:
                    t = dt.datetime.fromisoformat(c[len(STARTED_KEY):].strip())
                except ValueError:
                    return None
                return t if t.tzinfo else t.replace(tzinfo=dt.timezone.utc)
        return None

    def __getitem__(self, name: str):
        """A column by name: the required ones as arrays (``fault`` as int bits), ``phase`` and
        ``segment`` as text, any other as floats (empty cells NaN)."""
        if name in REQUIRED_COLUMNS:
            return getattr(self, name)
        if name in _TEXT:
            return self.columns[name]
        col = self.numeric(name)
        if col is None:
            raise KeyError(f"{self.source} has no numeric column {name!r}")
        return col

    def numeric(self, name: str) -> np.ndarray | None:
        """An optional column as floats (``None`` if absent or not numeric)."""
        col = self.columns.get(name)
        if col is None:
            return None
        try:
            return np.array([float(c) if c.strip() else math.nan for c in col])
        except ValueError:
            return None

    def fault_events(self) -> list[dict[str, Any]]:
        """Contiguous stretches with a fault: start/end time and the fault names."""
        events: list[dict[str, Any]] = []
        cur = None
        for k, f in enumerate(self.fault):
            if f and (cur is None or cur["bits"] != int(f)):
                if cur is not None:
                    events.append(cur)
                names = fault_names(int(f)) if f > 0 else (self.fault_text[k],)
                cur = {"start_s": float(self.t_s[k]), "end_s": float(self.t_s[k]), "bits": int(f),
                       "names": list(names), "text": self.fault_text[k]}
            elif f and cur is not None:
                cur["end_s"] = float(self.t_s[k])
            elif not f and cur is not None:
                events.append(cur)
                cur = None
        if cur is not None:
            events.append(cur)
        return events


def _fault_value(cell: str, src: str, where: str) -> int:
    """A fault cell → int bits: an integer (decimal or 0x..), or fault names (``stall_psi|estop``)."""
    s = cell.strip()
    if s in ("", "0", "none", "ok", "-", "False", "false"):
        return 0
    try:
        v = int(s, 0)
    except ValueError:
        try:
            fv = float(s)
        except ValueError:
            fv = None
        if fv is not None:
            if not math.isfinite(fv) or fv < 0 or fv != int(fv) or fv > 0xFFFF:
                raise BadInput(f"fault must be the 16 fault bits of the firmware (0 to 0xFFFF) or fault names, got {cell!r}",
                               file=src, where=where)
            return int(fv)
        by_name = {v: k for k, v in FAULT_NAMES.items()}
        bits = 0
        for name in s.replace("+", "|").replace(";", "|").replace(",", "|").replace(" ", "|").split("|"):
            if not name:
                continue
            bits |= by_name.get(name, 0x8000)  # unknown name: still a fault
        return bits
    if v < 0 or v > 0xFFFF:
        raise BadInput(f"fault must be the 16 fault bits of the firmware (0 to 0xFFFF), got {cell!r}", file=src, where=where)
    return v


def read_run_log(path: str | Path) -> RunLog:
    """Read and validate a run log CSV; raise :class:`BadInput` naming the row/column at fault.

    A truncated last line (the run crashed mid-write) is tolerated and dropped, with a warning in
    ``RunLog.warnings``.
    """
    path = Path(path)
    src = str(path)
    text = read_text(path, "run log")
    comments, rows = split_rows(text)
    _, header = header_row(rows, REQUIRED_COLUMNS, src, "run log")
    body = rows[1:]
    warnings = []
    if body and len(body[-1][1]) != len(header) and text and not text.endswith("\n"):
        warnings.append(f"line {body[-1][0]}: skipped a partial last row (the log was cut off mid-row)")
        body = body[:-1]  # last line cut off by a crash: at most one sample lost
    cols: dict[str, list[str]] = {h: [] for h in header}
    num = {c: [] for c in REQUIRED_COLUMNS if c != "fault"}
    faults, fault_text = [], []
    for lineno, cells in body:
        if len(cells) != len(header):
            raise BadInput(f"expected {len(header)} fields, got {len(cells)}", file=src, where=f"line {lineno}")
        for h, c in zip(header, cells):
            cols[h].append(c.strip())
        for c in num:
            num[c].append(number_cell(cells[header.index(c)].strip(), src, f"line {lineno}, column {c}"))
        cell = cells[header.index("fault")]
        faults.append(_fault_value(cell, src, f"line {lineno}, column fault"))
        fault_text.append(cell.strip())
    t = np.array(num["t_s"], float)
    if len(t) > 1 and np.any(np.diff(t) < 0):
        k = int(np.nonzero(np.diff(t) < 0)[0][0]) + 1
        raise BadInput(f"time goes backwards ({t[k - 1]:g} → {t[k]:g} s)", file=src, where=f"line {body[k][0]}, column t_s")
    return RunLog(t, *(np.array(num[c], float) for c in REQUIRED_COLUMNS[1:-1]), fault=np.array(faults, dtype=np.int64),
                  fault_text=fault_text, columns=cols, comments=comments, source=src, warnings=warnings)


#: the ``# acquisition:`` line of a run log read as a session
RUN_LOG_ACQUISITION = (f"{ACQUISITION_KEY} {CONTINUOUS} (the rows of a therapy run log: the gimbal and platform "
                       "encoders at every control period while the plan ran)")


def run_log_session(log: RunLog) -> Session:
    """The run's measured ψ, θ, φ (and times) as a continuous session, so that every therapy run can
    refine the model: the same readings a continuous acquisition records. Rows with a fault are left
    out (the rig was stopping); the run log's comments are kept."""
    ok = log.fault == 0
    if int(ok.sum()) < 4:
        raise BadInput(f"{int(ok.sum())} rows without a fault: too few to identify from", file=log.source)
    comments = [c for c in log.comments if not c.startswith(COMPLETE_KEY)] + [RUN_LOG_ACQUISITION]
    if any(c.startswith(COMPLETE_KEY) for c in log.comments):   # a whole log: so is the session made of it
        comments.append(f"{COMPLETE_KEY} {int(ok.sum())} samples")
    return Session(log.psi_deg[ok], log.theta_deg[ok], log.phi_deg[ok], t_s=log.t_s[ok], source=log.source,
                   comments=comments, warnings=list(log.warnings))


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------
def segment_kind(label: str) -> str:
    """``dfpf[1]:rep2`` → ``dfpf``; ``rest`` → ``rest``."""
    return str(label).split("[", 1)[0].split(":", 1)[0]


def platform_quaternions(psi_deg: np.ndarray, theta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), shape (n, 4), of ``Rz(ψ)·Rx(θ)·Ry(φ)``."""
    def q(axis: int, ang_deg: np.ndarray) -> np.ndarray:
        h = np.radians(np.asarray(ang_deg, float)) / 2
        out = np.zeros((len(h), 4))
        out[:, 0] = np.cos(h)
        out[:, 1 + axis] = np.sin(h)
        return out
    return qmul(qmul(q(2, psi_deg), q(0, theta_deg)), q(1, phi_deg))


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.column_stack([aw * bw - ax * bx - ay * by - az * bz,
                            aw * bx + ax * bw + ay * bz - az * by,
                            aw * by - ax * bz + ay * bw + az * bx,
                            aw * bz + ax * by - ay * bx + az * bw])


def swing_twist(quat: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split rotations ``q = swing·twist`` with twist about ``axis``: (twist angle, swing angle), deg.

    The twist angle is signed (right hand about ``axis``); the swing angle (≥ 0) is the rotation
    about axes perpendicular to ``axis``, i.e. the part of the motion not about the intended axis.
    """
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    w = quat[:, 0]
    p = quat[:, 1:] @ u
    norm = np.hypot(w, p)
    twist = np.degrees(2 * np.arctan2(p, w))
    twist = (twist + 180.0) % 360.0 - 180.0
    # |swing.w| = |q · twist| / |twist| = norm  (cos of half the swing angle)
    swing = np.degrees(2 * np.arccos(np.clip(norm, 0.0, 1.0)))
    return twist, swing


def off_axis(segments: list[str], psi_deg: np.ndarray, theta_deg: np.ndarray, phi_deg: np.ndarray,
             ttj_axis: np.ndarray, stj_axis: np.ndarray) -> dict[str, dict]:
    """Per single-axis segment kind: RMS/peak of the rotation not about the intended axis, and the
    range of the rotation about it (degrees)."""
    kinds = np.array([segment_kind(s) for s in segments])
    quat = platform_quaternions(psi_deg, theta_deg, phi_deg)
    ok = np.isfinite(quat).all(axis=1)
    out = {}
    for kind, axis, name in (("dfpf", ttj_axis, "TTJ"), ("inev", stj_axis, "STJ")):
        sel = (kinds == kind) & ok
        if not sel.any():
            continue
        twist, swing = swing_twist(quat[sel], axis)
        out[kind] = {"axis": name, "n": int(sel.sum()),
                     "rms_off_axis_deg": float(np.sqrt(np.mean(swing ** 2))),
                     "peak_off_axis_deg": float(np.max(swing)),
                     "about_axis_range_deg": [float(np.min(twist)), float(np.max(twist))]}
    return out


def tracking_stats(err_deg: np.ndarray) -> tuple[float, float]:
    """(RMS, peak) of the finite entries."""
    e = np.asarray(err_deg, float)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return math.nan, math.nan
    return float(np.sqrt(np.mean(e ** 2))), float(np.max(e))
