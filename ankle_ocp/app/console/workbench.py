"""The session folders of the visits the console works on, before and while they go into the record.

    WORK/<pid>/visit-<n>/     visit n's session folder: pattern_*, session_*, model*.json (the
                              designed session), protocol.toml, plan.csv, plan.summary.json,
                              run_log.csv and later runs' run_log-<k>.csv

A visit's number is the record's: a new visit takes the next number after the record's visits and
the folders here. The pipeline's stages write into the folder and, given the patient, register what
they made in the record (the session, the plan, each run's log as a version of run_log.csv), which
is where the pages read patients, visits, runs and files from.
Only the pseudonymous id names a folder.
"""
from __future__ import annotations

import re
from pathlib import Path

from ankle_ocp.errors import BadInput
from ankle_ocp.app.session_folder import next_run_log, run_logs

VISIT = re.compile(r"^visit-(\d{1,5})$")


class Workbench:
    """The folder of visits in progress (see the module docstring); ``check_pid`` is the record's."""

    def __init__(self, root: str | Path, check_pid):
        self.root = Path(root)
        self.check_pid = check_pid

    def ensure(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as exc:
            raise BadInput(f"cannot create the console's folder of visits ({exc.strerror})", file=str(self.root),
                           where="--work") from None

    def numbers(self, pid: str) -> list[int]:
        d = self.root / self.check_pid(pid)
        return sorted(int(m.group(1)) for p in d.iterdir() if (m := VISIT.match(p.name)) and p.is_dir()) \
            if d.is_dir() else []

    def folder(self, pid: str, n: int) -> Path | None:
        """Visit ``n``'s session folder here, or None (a visit only in the record)."""
        d = self.root / self.check_pid(pid) / f"visit-{int(n)}"
        return d if d.is_dir() else None

    def new(self, pid: str, recorded: list[int]) -> int:
        """A new visit's folder, numbered after the record's visits ``recorded`` and those here."""
        n = max(recorded + self.numbers(pid), default=0) + 1
        (self.root / self.check_pid(pid) / f"visit-{n}").mkdir(parents=True, mode=0o700)
        return n

    def renumber(self, pid: str, n: int, m: int) -> Path:
        """Visit ``n``'s folder becomes visit ``m``'s (the number the record gave it)."""
        src, dst = self.root / pid / f"visit-{n}", self.root / pid / f"visit-{m}"
        if dst.exists():
            raise BadInput(f"the record registered this visit as visit {m}, and the console already has a folder of "
                           f"that number: {dst}", where="visit")
        src.rename(dst)
        return dst

    next_log = staticmethod(next_run_log)
    run_logs = staticmethod(run_logs)
