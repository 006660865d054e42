"""One folder per patient session: every stage's files side by side, read with clear errors.

Layout (fixed names, so ``ankle-ocp report FOLDER`` finds everything)::

    session.csv          acquisition  (rig → identify)        docs/formats.md#session-csv
    model.json           identification (identify → plan)      docs/formats.md#model-json
    protocol.toml        therapy design (→ plan)               docs/formats.md#protocol-toml
    plan.csv             plan (plan → run)                     docs/formats.md#plan-csv
    plan.summary.json    the planner's summary, beside the plan
    run_log.csv          execution (run → analysis)            docs/formats.md#run-log
    report.html          ankle-ocp report

``ankle-ocp session`` (the designed acquisition) adds ``pattern_first.csv``,
``session_first.csv``, ``model_first.json``, ``pattern_second.csv`` and ``session_second.csv``,
and for each later stage K ``pattern_K.csv``, ``session_K.csv`` and the fit so far ``model_K-1.json``
(``--two-stage``: the first five only); its ``model.json`` is the joint fit of every session, and
without a ``session.csv`` the sessions stand for it (:meth:`SessionFolder.session_files`).

Any file may be missing (a stage not run yet); :meth:`SessionFolder.stages` says which. The
``load_*`` methods return ``None`` for a missing file and raise
:class:`~ankle_ocp.errors.BadInput` naming the file (and row/field) for a malformed one.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from ankle_ocp.errors import BadInput
from ankle_ocp.formats.plan import read_plan
from ankle_ocp.formats.runlog import RunLog, read_run_log
from ankle_ocp.formats.session import CONTINUOUS, combine_sessions, read_session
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
    "model_refined": "model_refined.json",       #: a therapy run's refinement of the model (its verdict inside)
}

#: the first two stages of ``ankle-ocp session`` (its ``model.json`` is FILES["model"])
TWO_STAGE_FILES = {
    "pattern_first": "pattern_first.csv",
    "session_first": "session_first.csv",
    "model_first": "model_first.json",
    "pattern_second": "pattern_second.csv",
    "session_second": "session_second.csv",
}

#: a session's later stages (not with ``--two-stage``): the most stages it makes, and
#: the names of their files (pattern_K.csv, session_K.csv for K >= 3; model_K.json for K >= 2)
MAX_STAGES = 24
STAGED_FILES = {**{f"{kind}_{k}": f"{kind}_{k}.csv" for k in range(3, MAX_STAGES + 1) for kind in ("pattern", "session")},
                **{f"model_{k}": f"model_{k}.json" for k in range(2, MAX_STAGES + 1)}}

#: (stage title, file key, command that produces it)
STAGES = (
    ("Acquisition", "session", "ankle-ocp acquire --rig ... --out session.csv"),
    ("Identification", "model", "ankle-ocp identify session.csv --out model.json"),
    ("Protocol", "protocol", "copy or write protocol.toml (default: trajectories/default_protocol.toml)"),
    ("Plan", "plan", "ankle-ocp plan model.json --protocol protocol.toml --out plan.csv"),
    ("Run", "run_log", "ankle-ocp run plan.csv --rig ... --log run_log.csv"),
)

def standard_input(path: str | Path, key: str) -> Path:
    """A command's input file, or a session folder meaning its standard file (``FILES[key]``)."""
    p = Path(path)
    if not p.is_dir():
        return p
    f = p / FILES[key]
    if not f.is_file():
        how = next((h for _, k, h in STAGES if k == key), "")
        raise BadInput(f"is a folder without {FILES[key]}" + (f" (made by: {how})" if how else ""), file=str(p))
    return f


def folder_protocol(given: str | Path, protocol: str | None) -> str | None:
    """``--protocol`` as given, else the session folder's ``protocol.toml`` when ``given`` is a folder
    that has one, else ``None`` (the default protocol)."""
    if protocol is None and Path(given).is_dir() and (Path(given) / FILES["protocol"]).is_file():
        return str(Path(given) / FILES["protocol"])
    return protocol


def default_output(given: str | None, inputs, option: str = "--out") -> str:
    """``given``, or the session folder among ``inputs`` when the output was left out."""
    if given is not None:
        return given
    folders = [Path(i) for i in inputs if Path(i).is_dir()]
    if len(folders) == 1:
        return str(folders[0]) + "/"
    raise BadInput("is required (or give a session folder as the input: its standard file names are used)",
                   where=option)


#: a run log of a session folder: run_log.csv, then run_log-2.csv, run_log-3.csv, ... for the later runs
RUN_LOG_NAME = re.compile(r"^run_log(?:-(\d{1,4}))?\.csv$")


def run_logs(folder: Path) -> list[Path]:
    """The run logs of a session folder, in the order they were made."""
    logs = [p for p in folder.iterdir() if RUN_LOG_NAME.match(p.name)] if folder.is_dir() else []
    return sorted(logs, key=lambda p: int(RUN_LOG_NAME.match(p.name).group(1) or 1))


def next_run_log(folder: Path) -> Path:
    """Where the next run's log goes: run_log.csv, then run_log-2.csv, run_log-3.csv, ..."""
    if not (folder / FILES["run_log"]).exists():
        return folder / FILES["run_log"]
    k = 2
    while (folder / f"run_log-{k}.csv").exists():
        k += 1
    return folder / f"run_log-{k}.csv"


class SessionFolder:
    """The files of one session (see module docstring)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / (FILES.get(key) or TWO_STAGE_FILES[key])

    def has(self, key: str) -> bool:
        return self.path(key).is_file()

    def check_folder(self) -> None:
        if not self.root.exists():
            raise BadInput("no such folder", file=str(self.root))
        if not self.root.is_dir():
            raise BadInput("is not a folder (expected a session folder with session.csv, model.json, ...)",
                           file=str(self.root))

    def session_files(self) -> list[Path]:
        """The acquisition's files: ``session.csv``, else the sessions of ``ankle-ocp session``
        (``session_first.csv``, ``session_second.csv``, ``session_3.csv`` ... in order)."""
        if self.has("session"):
            return [self.path("session")]
        later = sorted((p for p in self.root.glob("session_*.csv") if p.stem[8:].isdigit()), key=lambda p: int(p.stem[8:]))
        return [self.path(k) for k in ("session_first", "session_second") if self.has(k)] + later

    def stages(self) -> list[dict[str, Any]]:
        out = []
        for title, key, how in STAGES:
            files = self.session_files() if key == "session" else [self.path(key)] * self.has(key)
            out.append({"stage": title, "key": key, "file": " + ".join(p.name for p in files) or FILES[key],
                        "present": bool(files), "how": how})
        return out

    # --- loaders: None when missing, BadInput naming the file when malformed ---------------
    def load_session(self):
        """The folder's acquisitions as one session (a staged session's: its stop-and-go ones, the
        sweep is in the model's joint fit)."""
        files = self.session_files()
        if not files:
            return None
        loaded = [(read_session(p), str(p)) for p in files]
        if len(loaded) > 1:
            loaded = [(s, n) for s, n in loaded if s.header.acquisition != CONTINUOUS] or loaded[:1]
        return combine_sessions([s for s, _ in loaded], [n for _, n in loaded])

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
