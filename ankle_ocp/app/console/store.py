"""Where the console keeps patients until the patient record (``ankle_ocp.app.record``) is merged:
a folder of session folders, one per visit, that the command line can write into as well.

    STORE/<pid>/patient.json            side, ROM (DF, PF, INV, EV), when added
    STORE/<pid>/protocols/<name>.toml   the patient's saved protocols (PROTOCOL.toml)
    STORE/<pid>/visit-<n>/              a session folder (model.json, plan.csv, run logs, report.html)
    STORE/<pid>/visit-<n>/runs.json     each run of the visit: log file, outcome, stop reason

Only pseudonymous ids are kept: no name, no free text.
"""
from __future__ import annotations

import datetime as dt
import json
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ankle_ocp.errors import BadInput
from ankle_ocp.model import SIDES
from ankle_ocp.rom import Rom

#: a pseudonymous id: 2-32 letters, digits, '-' or '_', with at least one digit
PID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{1,31}$")
PROTOCOL_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,39}$")
VISIT = re.compile(r"^visit-(\d{1,4})$")


def check_pid(pid: str, where: str = "patient id") -> str:
    s = str(pid).strip()
    if not PID.match(s) or not any(c.isdigit() for c in s):
        raise BadInput(f"expected a pseudonymous code of 2-32 letters, digits, '-' or '_' with at least one digit "
                       f"(e.g. P0042), never a name; got {s!r}", where=where)
    return s


def write_json(path: Path, data) -> None:
    """Replace ``path`` whole (a temporary file, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass(frozen=True)
class Patient:
    pid: str
    side: str
    rom: Rom
    added: str


class ConsoleStore:
    """The folder store (see the module docstring)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def ensure(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BadInput(f"cannot create the store ({exc.strerror})", file=str(self.root), where="--store") from None

    def patients(self, query: str = "") -> list[Patient]:
        q = query.strip().lower()
        out = []
        for d in sorted(self.root.iterdir()) if self.root.is_dir() else ():
            if d.is_dir() and PID.match(d.name) and (d / "patient.json").is_file() and q in d.name.lower():
                out.append(self.patient(d.name))
        return out

    def patient(self, pid: str) -> Patient:
        pid = check_pid(pid)
        p = self.root / pid / "patient.json"
        if not p.is_file():
            raise KeyError(pid)
        d = json.loads(p.read_text())
        r = d["rom_deg"]
        return Patient(pid, d["side"], Rom(r["df"], r["pf"], r["inv"], r["ev"]), d["added"])

    def add_patient(self, pid: str, side: str, rom: Rom) -> Patient:
        pid = check_pid(pid)
        if side not in SIDES:
            raise BadInput(f"expected one of {', '.join(SIDES)}, got {side!r}", where="side")
        folder = self.root / pid
        if (folder / "patient.json").exists():
            raise BadInput(f"patient {pid} already exists", where="patient id")
        added = dt.datetime.now().astimezone().isoformat(timespec="seconds")
        write_json(folder / "patient.json", {"pid": pid, "side": side, "added": added,
                                             "rom_deg": {"df": rom.df, "pf": rom.pf, "inv": rom.inv, "ev": rom.ev}})
        return Patient(pid, side, rom, added)

    def visits(self, pid: str) -> list[int]:
        folder = self.root / check_pid(pid)
        return sorted(int(m.group(1)) for d in folder.iterdir() if (m := VISIT.match(d.name)) and d.is_dir())

    def new_visit(self, pid: str) -> int:
        self.patient(pid)
        n = max(self.visits(pid), default=0) + 1
        (self.root / pid / f"visit-{n}").mkdir()
        return n

    def visit_dir(self, pid: str, n: int) -> Path:
        d = self.root / check_pid(pid) / f"visit-{int(n)}"
        if not d.is_dir():
            raise KeyError((pid, n))
        return d

    def files(self, pid: str, n: int) -> list[str]:
        """The visit's files, as paths relative to the store (what the download route serves)."""
        d = self.visit_dir(pid, n)
        return [str(p.relative_to(self.root)) for p in sorted(d.iterdir()) if p.is_file() and not p.name.endswith(".tmp")]

    def runs(self, pid: str, n: int) -> list[dict]:
        p = self.visit_dir(pid, n) / "runs.json"
        return json.loads(p.read_text()) if p.is_file() else []

    def add_run(self, pid: str, n: int, entry: dict) -> None:
        runs = self.runs(pid, n) + [entry]
        write_json(self.visit_dir(pid, n) / "runs.json", runs)

    def next_log(self, pid: str, n: int) -> Path:
        d = self.visit_dir(pid, n)
        k = 1
        while (d / f"run_log-{k}.csv").exists():
            k += 1
        return d / f"run_log-{k}.csv"

    def protocols(self, pid: str) -> list[str]:
        d = self.root / check_pid(pid) / "protocols"
        return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []

    def protocol_path(self, pid: str, name: str) -> Path:
        if not PROTOCOL_NAME.match(str(name)):
            raise BadInput(f"expected a name of letters, digits, '-' or '_' (at most 40), got {name!r}",
                           where="protocol name")
        return self.root / check_pid(pid) / "protocols" / f"{name}.toml"
