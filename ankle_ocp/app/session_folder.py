"""One folder per patient session: every stage's files side by side, read with clear errors.

Layout (fixed names, so ``ankle-ocp report FOLDER`` finds everything)::

    session.csv          acquisition  (rig → identify)        interfaces.md "Session CSV"
    model.json           identification (identify → plan)      interfaces.md "Model JSON"
    protocol.toml        therapy design (→ plan)               interfaces.md "Protocol TOML"
    plan.csv             plan (plan → run)                     interfaces.md "Plan CSV"
    plan.summary.json    the planner's summary, beside the plan
    run_log.csv          execution (run → analysis)            interfaces.md "Run log CSV"
    report.html          ankle-ocp report

Any file may be missing (a stage not run yet); :meth:`SessionFolder.stages` says which. The
``load_*`` methods return ``None`` for a missing file and raise
:class:`~ankle_ocp.errors.BadInput` naming the file (and row/field) for a malformed one.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ankle_ocp.errors import BadInput
from ankle_ocp.faults import FAULT_NAMES, fault_names
from ankle_ocp.formats.csvtext import read_text, split_rows
from ankle_ocp.formats.plan import read_plan
from ankle_ocp.formats.session import read_session
from ankle_ocp.model import PatientModel
from trajectories.protocol import Protocol

FILES = {
    "session": "session.csv",
    "model": "model.json",
    "protocol": "protocol.toml",
    "plan": "plan.csv",
    "plan_summary": "plan.summary.json",
    "run_log": "run_log.csv",
    "report": "report.html",
}

#: (stage title, file key, command that produces it)
STAGES = (
    ("Acquisition", "session", "ankle-ocp acquire --rig ... --out session.csv"),
    ("Identification", "model", "ankle-ocp identify session.csv --out model.json"),
    ("Protocol", "protocol", "copy or write protocol.toml (default: trajectories/default_protocol.toml)"),
    ("Plan", "plan", "ankle-ocp plan model.json --protocol protocol.toml --out plan.csv"),
    ("Run", "run_log", "ankle-ocp run plan.csv --rig ... --log run_log.csv"),
)

RUN_LOG_REQUIRED = ("t_s", "psi_cmd_deg", "theta_cmd_deg", "psi_deg", "theta_deg", "phi_deg", "fault")


@dataclass
class RunLog:
    """A run log read back (interfaces.md "Run log CSV"): at least the required columns."""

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

    def __len__(self) -> int:
        return len(self.t_s)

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
            if not math.isfinite(fv) or fv < 0 or fv != int(fv):
                raise BadInput(f"fault must be a non-negative integer or fault names, got {cell!r}", file=src, where=where)
            return int(fv)
        by_name = {v: k for k, v in FAULT_NAMES.items()}
        bits = 0
        for name in s.replace("+", "|").replace(";", "|").replace(",", "|").replace(" ", "|").split("|"):
            if not name:
                continue
            bits |= by_name.get(name, 0x8000)  # unknown name: still a fault
        return bits
    if v < 0:
        raise BadInput(f"fault must be a non-negative integer, got {cell!r}", file=src, where=where)
    return v


def read_run_log(path: str | Path) -> RunLog:
    """Read and validate a run log CSV; raise :class:`BadInput` naming the row/column at fault.

    A truncated last line (the run crashed mid-write) is tolerated and dropped.
    """
    path = Path(path)
    src = str(path)
    text = read_text(path, "run log")
    comments, rows = split_rows(text)
    if not rows:
        raise BadInput("empty run log (expected a header row with " + ", ".join(RUN_LOG_REQUIRED) + ")", file=src)
    hline, header = rows[0]
    header = [h.strip() for h in header]
    missing = [c for c in RUN_LOG_REQUIRED if c not in header]
    if missing:
        raise BadInput(f"missing column {missing[0]!r} (expected at least {', '.join(RUN_LOG_REQUIRED)})",
                       file=src, where=f"line {hline}")
    body = rows[1:]
    if body and len(body[-1][1]) != len(header) and text and not text.endswith("\n"):
        body = body[:-1]  # last line cut off by a crash: at most one sample lost
    cols: dict[str, list[str]] = {h: [] for h in header}
    num = {c: [] for c in RUN_LOG_REQUIRED if c != "fault"}
    faults, fault_text = [], []
    for lineno, cells in body:
        if len(cells) != len(header):
            raise BadInput(f"expected {len(header)} fields, got {len(cells)}", file=src, where=f"line {lineno}")
        for h, c in zip(header, cells):
            cols[h].append(c.strip())
        for c in num:
            cell = cells[header.index(c)].strip()
            try:
                v = float(cell)
            except ValueError:
                raise BadInput(f"expected a number, found {cell!r}", file=src, where=f"line {lineno}, column {c}") from None
            if not math.isfinite(v):
                raise BadInput(f"expected a finite number, found {cell!r}", file=src, where=f"line {lineno}, column {c}")
            num[c].append(v)
        cell = cells[header.index("fault")]
        faults.append(_fault_value(cell, src, f"line {lineno}, column fault"))
        fault_text.append(cell.strip())
    t = np.array(num["t_s"], float)
    if len(t) > 1 and np.any(np.diff(t) < 0):
        k = int(np.nonzero(np.diff(t) < 0)[0][0]) + 1
        raise BadInput(f"time goes backwards ({t[k - 1]:g} → {t[k]:g} s)", file=src, where=f"line {body[k][0]}, column t_s")
    return RunLog(t, *(np.array(num[c], float) for c in RUN_LOG_REQUIRED[1:-1]), fault=np.array(faults, dtype=np.int64),
                  fault_text=fault_text, columns=cols, comments=comments, source=src)


class SessionFolder:
    """The files of one session (see module docstring)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / FILES[key]

    def has(self, key: str) -> bool:
        return self.path(key).is_file()

    def check_folder(self) -> None:
        if not self.root.exists():
            raise BadInput("no such folder", file=str(self.root))
        if not self.root.is_dir():
            raise BadInput("is not a folder (expected a session folder with session.csv, model.json, ...)",
                           file=str(self.root))

    def stages(self) -> list[dict[str, Any]]:
        return [{"stage": title, "key": key, "file": FILES[key], "present": self.has(key), "how": how}
                for title, key, how in STAGES]

    def known_files(self) -> list[Path]:
        """Files of ours present in the folder (what ``--force`` may replace)."""
        return [self.path(k) for k in FILES if self.path(k).exists()]

    # --- loaders: None when missing, BadInput naming the file when malformed ---------------
    def load_session(self):
        if not self.has("session"):
            return None
        return read_session(self.path("session"))

    def load_model(self):
        if not self.has("model"):
            return None
        return PatientModel.load(self.path("model"))

    def load_model_dict(self) -> dict | None:
        if not self.has("model"):
            return None
        return _read_json(self.path("model"))

    def load_protocol(self):
        if not self.has("protocol"):
            return None
        return Protocol.load(self.path("protocol"))

    def load_plan(self):
        if not self.has("plan"):
            return None
        return read_plan(self.path("plan"))

    def load_plan_summary(self) -> dict | None:
        if not self.has("plan_summary"):
            return None
        d = _read_json(self.path("plan_summary"))
        if not isinstance(d, dict):
            raise BadInput("expected a JSON object (the planner's summary)", file=str(self.path("plan_summary")))
        return d

    def load_run_log(self) -> RunLog | None:
        if not self.has("run_log"):
            return None
        return read_run_log(self.path("run_log"))


def _read_json(path: Path) -> Any:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"cannot read ({exc.__class__.__name__})", file=str(path)) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadInput(f"not valid JSON ({exc.msg})", file=str(path), where=f"line {exc.lineno}") from None
