"""The patient record in the pipeline: the patient a stage works for, what the record allows before
a motion or a plan, and the registration of what a stage made.

A request's ``patient`` (:class:`PatientRef`: a pseudonymous id and the record it is in) makes the
stage open that record (SQLAlchemy is imported then, not before), refuse before anything moves or
is written what the record does not allow, and register what it wrote. A registration never loses
what was recorded: one that fails is the result's ``recorded`` (:class:`Recorded`: one line, the
files left as they are for ``ankle-ocp db import`` later), and the stage's own outcome stands.
"""
from __future__ import annotations

import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from ankle_ocp.errors import AnkleOcpError, BadInput
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom

if TYPE_CHECKING:
    from ankle_ocp.app.record import PatientInfo, Record, Registration


@dataclass(frozen=True)
class RecordRef:
    """Where the patient record is: ``db`` an SQLAlchemy URL or an SQLite file (None: ``$ANKLE_OCP_DB``,
    else ``record.sqlite`` in the state folder of ``ankle-ocp home``); ``store`` its file store
    (None: beside an SQLite file, else ``$ANKLE_OCP_STORE`` or the state folder's)."""

    db: str | None = None
    store: str | None = None

    def open(self) -> "Record":
        from ankle_ocp.app.record import open_record  # local import: SQLAlchemy, loaded only by a stage with a patient
        return open_record(self.db, self.store)


@dataclass(frozen=True)
class PatientRef:
    """The patient a stage works for: ``pid`` (pseudonymous) in the record ``record``."""

    pid: str
    record: RecordRef = field(default_factory=RecordRef)

    def import_command(self, folder: str | Path) -> str:
        """The command that registers ``folder`` for this patient later."""
        words = ["ankle-ocp", "db", "import", str(folder), "--patient", self.pid]
        if self.record.db is not None:
            words += ["--db", self.record.db]
        return " ".join(shlex.quote(w) for w in words)


@dataclass(frozen=True)
class Recorded:
    """What a stage's registration did: ``registration`` (what it added to which visit), or ``error``,
    the one line of why it failed (with the command that registers the files later) and its exit code."""

    registration: "Registration | None" = None
    error: str | None = None
    exit_code: int = 0

    @property
    def ok(self) -> bool:
        return self.error is None

    def line(self) -> str:
        return self.error if self.error is not None else self.registration.line()


def register(patient: PatientRef, what: str, folder: str | Path, fn: Callable[["Record"], "Registration"]) -> Recorded:
    """``fn`` on the opened record; a failure becomes :class:`Recorded` with one line naming what was
    not registered and how to register it later (this never raises for the record's sake: what a
    stage made is kept as it is whatever the record does)."""
    try:
        with patient.record.open() as rec:
            return Recorded(fn(rec))
    except AnkleOcpError as exc:
        why, code = str(exc), exc.exit_code
    except Exception as exc:                        # noqa: BLE001 - after a motion nothing of the record may raise
        why, code = f"{exc.__class__.__name__}: {exc}", 3
    return Recorded(None, f"{what} not registered for patient {patient.pid}: {why}; the files are kept as they are "
                          f"(register them with: {patient.import_command(folder)})", code)


def with_record(patient: PatientRef, fn: Callable[["Record"], Any]) -> Any:
    """``fn`` on the opened record (its refusals raised as they are: before anything moves)."""
    with patient.record.open() as rec:
        return fn(rec)


def check_model_is_patients(info: "PatientInfo", model: PatientModel, source: str) -> None:
    """Refuse (exit 2) a model of another foot than the record's, or naming another patient."""
    if model.side != info.side:
        raise BadInput(f"is a model of a {model.side} foot; patient {info.pid} is recorded with the {info.side} foot",
                       file=source)
    mid = model.extra.get("patient_id")
    if isinstance(mid, str) and mid and mid != info.pid:
        raise BadInput(f"is the model of patient {mid!r}, not of {info.pid!r}", file=source)


def record_rom(info: "PatientInfo", what: str) -> Rom:
    """The patient's current ROM in the record; refused (exit 2) when none was entered."""
    if info.rom is None:
        raise BadInput(f"patient {info.pid} has no ROM in the record ('ankle-ocp patient rom {info.pid} DF,PF,INV,EV' "
                       f"enters the one measured today): {what}")
    return info.rom


def narrower(a: Rom, b: Rom) -> Rom:
    """The ROM inside both ``a`` and ``b``."""
    return Rom(min(a.df, b.df), min(a.pf, b.pf), min(a.inv, b.inv), min(a.ev, b.ev))
