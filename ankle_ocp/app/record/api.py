"""The patient record's API: patients, their visits and what was made at each, the guard before motion.

``open_record(url)`` → :class:`Record`. Registration reads the files it registers (session CSV,
model JSON, plan CSV and its summary, run log) with the formats' own readers, stores their bytes
in the content-addressed store first and then writes every row of one registration in one
transaction with its audit entry: a registration is in the record whole or not at all.

Figures are computed from the bytes (a plan's samples hash from its CSV, a model's hash from its
axes, a run's outcome from its rows), never taken from a file's claim about itself; the record's
ROM comes only from what the clinician entered (``patient add --rom``, ``patient rom``, a
registration's ``rom=``), never from a plan's summary.
"""
from __future__ import annotations

import datetime as dt
import getpass
import json
import math
import re
import socket
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
from sqlalchemy import func, select, text
from sqlalchemy.orm import Session

from ankle_ocp.app.record import db as dbm
from ankle_ocp.app.record.chain import GENESIS, chain_hash
from ankle_ocp.app.record.schema import (Acquisition, Audit, Identification, Patient, PlanRecord, ProtocolRecord,
                                         RomMeasure, RunRecord, StoredFile, Visit, VisitFile)
from ankle_ocp.app.record.store import FileStore, sha256_bytes
from ankle_ocp.app.session_folder import FILES, STAGED_FILES, TWO_STAGE_FILES, run_logs
from ankle_ocp.envelope import ModelEnvelope, PopulationEnvelope
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.plan import read_plan, samples_hash, summary_path
from ankle_ocp.formats.runlog import read_run_log, tracking_stats
from ankle_ocp.formats.session import read_session
from ankle_ocp.formats.tomltext import parse_toml
from ankle_ocp.model import SIDES, PatientModel, model_hash, physical_problem
from ankle_ocp.rom import Rom
from trajectories.protocol import Protocol

#: a pseudonymous id: 2-32 letters, digits, '-' or '_', starting with a letter or digit, with at least one digit
PID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{1,31}$")
#: a saved protocol's name: letters, digits, '-' or '_', at most 40
PROTOCOL_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,39}$")
MAX_PROTOCOL_BYTES = 64 * 1024
MAX_NOTES = 2000
#: the session folder's files the record keeps (every other file is left where it is)
KEPT_FILES = tuple(FILES.values()) + tuple(TWO_STAGE_FILES.values()) + tuple(STAGED_FILES.values())
STAGED_SESSIONS = tuple(n for k, n in STAGED_FILES.items() if k.startswith("session"))
SESSION_NAMES = (FILES["session"], TWO_STAGE_FILES["session_first"], TWO_STAGE_FILES["session_second"]) + STAGED_SESSIONS
MODEL_NAMES = ((FILES["model"], TWO_STAGE_FILES["model_first"], FILES["model_refined"])
               + tuple(n for k, n in STAGED_FILES.items() if k.startswith("model")))
REFINED = FILES["model_refined"]
PLAN, SUMMARY, PROTOCOL, RUN_LOG, REPORT = (FILES[k] for k in ("plan", "plan_summary", "protocol", "run_log", "report"))
#: recorded on the rig, or what a recording was made from: a changed one is an edit, refused (a file made
#: again, a model, protocol, plan or report, is the next version of its name; a run log another run's
#: when its start differs)
FIXED_NAMES = SESSION_NAMES + (TWO_STAGE_FILES["pattern_first"], TWO_STAGE_FILES["pattern_second"]) + tuple(
    n for k, n in STAGED_FILES.items() if k.startswith("pattern"))
#: joint angles of a plan may pass the record's ROM by this much (deg): the CSV's rounding, as run's own check
JOINT_TOL_DEG = 0.05
REP = re.compile(r":rep\d+$")


def check_pid(pid: str, where: str = "ID") -> str:
    """A patient id the record accepts: pseudonymous, never a name or a path."""
    s = str(pid)
    if any(c in s for c in "/\\") or s in (".", ".."):
        raise BadInput(f"a patient id is a code, not a path: {s!r} contains a path separator", where=where)
    if not PID.match(s):
        raise BadInput(f"expected a pseudonymous id of 2-32 letters, digits, '-' or '_' (e.g. P0042), got {s!r}",
                       where=where)
    if not any(c.isdigit() for c in s):
        raise BadInput(f"{s!r} looks like a name; a patient id is a pseudonymous code with at least one digit "
                       "(e.g. P0042): names are never stored", where=where)
    return s


def check_side(side: str, where: str = "--side") -> str:
    if side not in SIDES:
        raise BadInput(f"expected one of {', '.join(SIDES)}, got {side!r}", where=where)
    return side


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def _utc(t: dt.datetime) -> dt.datetime:
    return t.replace(tzinfo=dt.timezone.utc) if t.tzinfo is None else t.astimezone(dt.timezone.utc)


def _actor() -> str:
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = "?"
    return f"{user}@{socket.gethostname()}"[:128]


def _measured_at(visit_date: dt.datetime) -> dt.datetime:
    """When a visit's ROM was measured: the visit's time; a visit of today known only by its date
    (midnight) was measured now, after anything entered earlier today."""
    now = _now()
    return max(visit_date, now) if visit_date.date() == now.date() else visit_date


def _rom_of(row) -> Rom:
    return Rom(row.df, row.pf, row.inv, row.ev)


def _finite(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


# --------------------------------------------------------------------------------------------------
# What the API hands back
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PatientInfo:
    pid: str
    side: str
    notes: str
    created_at: dt.datetime
    visits: int
    rom: Rom | None                     #: the current ROM in the record


@dataclass(frozen=True)
class ModelRef:
    """A registered identification."""

    id: int
    visit: int
    name: str
    model_hash: str
    sha256: str
    angles_deg: tuple[float, float, float, float]   #: theta_z, theta_y, phi_z, phi_y
    ci95_deg: tuple[float | None, float | None]     #: TTJ, STJ
    accepted: bool


@dataclass
class Registration:
    """What one registration added (``added`` empty: it was all there already)."""

    pid: str
    visit: int
    new_visit: bool
    added: list[str] = field(default_factory=list)
    already: list[str] = field(default_factory=list)
    versions: dict[str, int] = field(default_factory=dict)   #: the version each added name got
    further: list[str] = field(default_factory=list)         #: the folder's later run logs registered

    def line(self) -> str:
        if self.further and not self.added:
            return f"patient {self.pid}: visit {self.visit}: registered {', '.join(self.further)}"
        if not self.added:
            return (f"patient {self.pid}: already registered as visit {self.visit} "
                    f"({', '.join(self.already) or 'no files'}); nothing added")
        what = "new visit" if self.new_visit else "visit"
        names = [n if self.versions.get(n, 1) == 1 else f"{n} (version {self.versions[n]})" for n in self.added]
        return f"patient {self.pid}: {what} {self.visit}: registered {', '.join(names + self.further)}"


@dataclass(frozen=True)
class FileVersion:
    """One version of a visit's file in the store."""

    name: str
    version: int
    sha256: str
    added_at: dt.datetime


@dataclass(frozen=True)
class VisitRow:
    """One visit for ``patient show`` and ``progress``."""

    number: int
    date: dt.datetime
    folder: str | None
    rom: Rom | None                                 #: the ROM in force at the visit
    model: ModelRef | None                          #: the visit's latest accepted identification
    acquisitions: int
    samples: int
    runs: int
    reps: int
    exercise_min: float
    rms_tracking_deg: float | None                  #: the worst run's
    peak_tracking_deg: float | None
    closest_past_deg: float | None                  #: the closest any run came to the envelope (< 0 inside)
    outcomes: tuple[str, ...]
    reports: tuple[FileVersion, ...] = ()           #: every version of the visit's report, the latest last
    #: the verdicts of the visit's run refinements, in order (accepted: the visit's model; else flagged, not used)
    refinements: tuple[str, ...] = ()


@dataclass(frozen=True)
class CheckReport:
    revision: str
    patients: int
    visits: int
    files: int
    missing: tuple[str, ...]        #: referenced, not in the store
    bad: tuple[str, ...]            #: in the store, bytes not matching the name
    unreferenced: int               #: whole files no row refers to (a registration killed before its commit)
    stale_tmp: int                  #: temporary files of dead processes removed
    audit_entries: int
    audit_break: int | None         #: the first audit id whose chain hash is wrong
    integrity: str                  #: the database's own check

    @property
    def ok(self) -> bool:
        return not self.missing and not self.bad and self.audit_break is None and self.integrity == "ok"


@dataclass(frozen=True)
class ProtocolRef:
    """A saved protocol of a patient: the newest version of its name."""

    name: str
    sha256: str
    created_at: dt.datetime
    versions: int


@dataclass(frozen=True)
class RunRow:
    """One run of a visit, as the record has it (figures from its log's rows)."""

    log_name: str | None                #: the log's name in the visit's files
    log_sha256: str
    outcome: str                        #: completed, stopped, cut off
    stop_reason: str | None
    reps_done: int
    exercise_s: float
    rms_tracking_deg: float | None
    closest_past_deg: float | None
    created_at: dt.datetime


@dataclass(frozen=True)
class GuardResult:
    """What ``run`` may do with a plan the record allowed: the ROM to guard it with."""

    rom: Rom
    plan_id: int
    model: ModelRef


# --------------------------------------------------------------------------------------------------
# Reading a session folder's files into rows (no database here)
# --------------------------------------------------------------------------------------------------
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadInput(f"not readable JSON ({exc.__class__.__name__})", file=str(path)) from None


def _acquisition_facts(path: Path, rom: Rom | None, side: str) -> dict:
    s = read_session(path)
    h = s.header
    outcome = "complete" if h.complete is not None and h.complete == s.n else "cut off"
    facts: dict[str, Any] = {"n_samples": int(s.n), "outcome": outcome, "stop_reason": h.stopped}
    if rom is not None and s.n:
        ex = PopulationEnvelope(rom, side).measured(s.psi_deg, s.theta_deg, s.phi_deg)
        facts.update(_closest(ex))
    return facts


def _closest(ex) -> dict:
    if not math.isfinite(ex.value_deg):
        return {"closest_what": ex.what}
    return {"closest_what": ex.what, "closest_value_deg": float(ex.value_deg),
            "closest_past_deg": float(ex.past_deg), "closest_margin_deg": float(ex.margin_deg)}


def accepted_model(name: str, model: PatientModel) -> bool:
    """Whether a visit's model becomes the patient's model: the session's joint fit (model.json), or a
    therapy run's refinement (model_refined.json) whose verdict against the model it refines is
    'accepted' (one the data disagree with is kept, flagged, and not used); never an unphysical one."""
    if physical_problem(model) is not None:
        return False
    if name == REFINED:
        ref = model.extra.get("refinement")
        return isinstance(ref, dict) and ref.get("accepted") is True
    return name == FILES["model"]


def refinement_flag(model: PatientModel) -> str | None:
    """A refinement's verdict when it is not accepted ('disagrees', 'not better'), else None."""
    ref = model.extra.get("refinement")
    if isinstance(ref, dict) and ref.get("accepted") is not True and isinstance(ref.get("verdict"), str):
        return ref["verdict"]
    return None


def _model_facts(path: Path) -> tuple[PatientModel, dict]:
    model = PatientModel.load(path)
    cov = model.extra.get("covariance_axes_deg2")
    fit = model.extra.get("fit") if isinstance(model.extra.get("fit"), dict) else {}
    n = fit.get("n_samples")
    return model, {"model_hash": model_hash(model), "side": model.side,
                   "ttj_theta_z_deg": model.theta_z_deg, "ttj_theta_y_deg": model.theta_y_deg,
                   "stj_phi_z_deg": model.phi_z_deg, "stj_phi_y_deg": model.phi_y_deg,
                   "ttj_ci95_deg": _finite(model.ttj_ci95_deg), "stj_ci95_deg": _finite(model.stj_ci95_deg),
                   "covariance_json": json.dumps(cov) if cov is not None else None,
                   "n_samples": int(n) if isinstance(n, int) else None}


def _summary_rom(summary: dict, sp: Path) -> Rom:
    r = summary.get("rom_deg")
    try:
        return Rom(*(float(r[k]) for k in ("df", "pf", "inv", "ev")))
    except (KeyError, TypeError, ValueError):
        raise BadInput(f"expected df, pf, inv, ev in degrees, got {r!r}", file=str(sp), where="field rom_deg") from None


def _plan_facts(plan_path: Path) -> tuple[Any, dict, dict]:
    plan = read_plan(plan_path)
    sp = summary_path(plan_path)
    if not sp.is_file():
        raise BadInput(f"the plan has no summary {sp.name} beside it: cannot register it", file=str(plan_path))
    summary = _read_json(sp)
    if not isinstance(summary, dict):
        raise BadInput("expected a JSON object (the planner's summary)", file=str(sp))
    computed = samples_hash(plan)
    if summary.get("plan_samples_hash") != computed:
        raise BadInput(f"the plan's samples do not match plan_samples_hash of {sp.name} (edited after planning): "
                       "not registered", file=str(plan_path))
    if not isinstance(summary.get("model_hash"), str):
        raise BadInput("the summary has no model_hash (made by an older planner?): re-plan", file=str(sp))
    rom = _summary_rom(summary, sp)
    reps = len({s for s in plan.segment if REP.search(s)})
    return plan, summary, {"plan_hash": computed, "model_hash": summary["model_hash"], "rom_df": rom.df,
                           "rom_pf": rom.pf, "rom_inv": rom.inv, "rom_ev": rom.ev,
                           "duration_s": float(plan.duration), "reps": reps}


def _run_facts(log_path: Path, model: PatientModel | None, rom: Rom | None) -> dict:
    lg = read_run_log(log_path)
    phase = np.asarray(lg["phase"]) if "phase" in lg.columns else np.array(["plan"] * len(lg))
    seg = list(lg["segment"]) if "segment" in lg.columns else [""] * len(lg)
    closed = any(c.startswith("complete:") for c in lg.comments)
    stopped = bool(np.any(phase == "stop")) or bool(np.any(lg.fault != 0))
    outcome = "cut off" if not closed else ("stopped" if stopped else "completed")
    in_plan = phase == "plan"
    reps_seen = [s for s, p in zip(seg, in_plan) if p and REP.search(s)]
    reps = len(dict.fromkeys(reps_seen))
    if reps and outcome != "completed":
        reps -= 1                                   # the rep it was in when it stopped is not done
    dt_s = float(np.median(np.diff(lg.t_s))) if len(lg) > 1 else 0.0
    err = lg.numeric("tracking_err_deg")
    rms, peak = tracking_stats(err[in_plan]) if err is not None and in_plan.any() else (math.nan, math.nan)
    reason = next((c.split("stopped:", 1)[1].strip().split(" (")[0] for c in lg.comments
                   if c.startswith("run stopped:")), None)
    facts: dict[str, Any] = {"outcome": outcome, "stop_reason": reason, "reps_done": max(reps, 0),
                             "started_at": lg.started,
                             "exercise_s": float(in_plan.sum()) * dt_s,
                             "rms_tracking_deg": _finite(rms), "peak_tracking_deg": _finite(peak)}
    if model is not None and rom is not None and len(lg):
        facts.update(_closest(ModelEnvelope(model, rom).measured(lg.psi_deg, lg.theta_deg, lg.phi_deg)))
    return facts


def _folder_date(root: Path, models: dict[str, PatientModel]) -> dt.datetime:
    """When a visit took place: its model's date, else the time of its first session file."""
    m = models.get(FILES["model"]) or next(iter(models.values()), None)
    d = m.extra.get("date") if m is not None else None
    if isinstance(d, str):
        try:
            return dt.datetime.fromisoformat(d).replace(tzinfo=dt.timezone.utc)
        except ValueError:
            pass
    first = next((root / n for n in SESSION_NAMES + MODEL_NAMES if (root / n).is_file()), root)
    return dt.datetime.fromtimestamp(first.stat().st_mtime, dt.timezone.utc)


@dataclass
class FolderContents:
    """A session folder read and checked for one patient, nothing stored yet (:func:`read_folder`)."""

    pid: str
    root: Path
    present: list[str]                  #: the kept files found, by name
    blobs: dict[str, bytes]
    shas: dict[str, str]
    digest: str                         #: the visit's identity: sha256 of its acquisition files (or model)
    facts: dict[str, dict]              #: the rows' figures, per file
    when: dt.datetime
    run_model: PatientModel | None = None   #: the model a run of the folder's plan is judged about
    plan_rom: Rom | None = None             #: the ROM of the folder's plan


def read_folder(folder: str | Path, patient: "PatientInfo", rom: Rom | None = None,
                date: dt.datetime | None = None, files: dict[str, Path] | None = None,
                names: tuple[str, ...] = KEPT_FILES) -> FolderContents:
    """Read every kept file of ``folder`` with the formats' readers and compute its rows' figures;
    refuse (BadInput) a folder of another patient or foot, an edited plan, a malformed file.
    ``files``: a file made elsewhere that stands for the folder's file of that name (a report
    written with ``--out``); ``names``: only these of the folder's files (the acquisition and its
    models, say, before a plan is made)."""
    pid = patient.pid
    root = Path(folder)
    if not root.is_dir():
        raise BadInput("no such session folder" if not root.exists() else "is not a folder", file=str(root))
    paths = {n: root / n for n in names if n in KEPT_FILES and (root / n).is_file()}
    for n, f in (files or {}).items():
        if n not in KEPT_FILES:
            raise ValueError(f"not a file of a session folder: {n!r}")
        paths[n] = Path(f)
    present = [n for n in KEPT_FILES if n in paths]
    origin = [n for n in present if n in SESSION_NAMES] or [n for n in present if n in MODEL_NAMES]
    if not origin:
        raise BadInput(f"no session CSV or model JSON here ({', '.join(SESSION_NAMES + MODEL_NAMES)}): "
                       "not a session folder", file=str(root))
    # read and check everything before anything is stored
    blobs = {n: paths[n].read_bytes() for n in present}
    shas = {n: sha256_bytes(b) for n, b in blobs.items()}
    digest = sha256_bytes("\n".join(f"{n} {shas[n]}" for n in sorted(origin)).encode())
    use_rom = rom or patient.rom
    facts: dict[str, dict] = {}
    models: dict[str, PatientModel] = {}
    for n in present:
        if n in SESSION_NAMES:
            facts[n] = _acquisition_facts(paths[n], use_rom, patient.side)
        elif n in MODEL_NAMES:
            m, f = _model_facts(paths[n])
            if m.side != patient.side:
                raise BadInput(f"is a model of a {m.side} foot; patient {pid} is recorded with the {patient.side} "
                               "foot: not registered", file=str(paths[n]))
            mid = m.extra.get("patient_id")
            if isinstance(mid, str) and mid and mid != pid:
                raise BadInput(f"is the model of patient {mid!r}, not of {pid!r}: not registered",
                               file=str(paths[n]))
            f["accepted"] = accepted_model(n, m)
            models[n], facts[n] = m, f
    plan_rom, planned_for = None, []
    if PLAN in present:
        _, _, pf = _plan_facts(paths[PLAN])
        facts[PLAN] = pf
        plan_rom = Rom(pf["rom_df"], pf["rom_pf"], pf["rom_inv"], pf["rom_ev"])
        # the plan is of the folder's model.json, or of a run's refinement (model_refined.json), or of
        # the model that refinement refined (the plan the run that made it ran)
        planned_for = [n for n in (FILES["model"], REFINED) if n in models and pf["model_hash"] == facts[n]["model_hash"]]
        refined_from = (models[REFINED].extra.get("refinement") or {}).get("previous_model_hash") \
            if REFINED in models else None
        if FILES["model"] in models and not planned_for and pf["model_hash"] != refined_from:
            raise BadInput(f"the plan was made for another model than {FILES['model']} of this folder "
                           "(model_hash differs): not registered", file=str(paths[PLAN]))
    if RUN_LOG in present:
        facts[RUN_LOG] = _run_facts(paths[RUN_LOG], _run_model(models, planned_for, PLAN in present), plan_rom)
    when = _utc(date) if date else _folder_date(root, models)
    return FolderContents(pid, root, present, blobs, shas, digest, facts, when,
                          _run_model(models, planned_for, PLAN in present), plan_rom)


def _run_model(models: dict[str, PatientModel], planned_for: list[str], planned: bool) -> PatientModel | None:
    """The model a run of the folder is judged about: its plan's, else the folder's model.json."""
    return models.get(planned_for[0]) if planned and planned_for else models.get(FILES["model"])


# --------------------------------------------------------------------------------------------------
# The record
# --------------------------------------------------------------------------------------------------
class Record:
    """One patient record: a database and its file store (see the module docstring)."""

    def __init__(self, loc: dbm.Location):
        self.loc = loc
        self.store = FileStore(loc.store_root)
        self.engine = dbm.make_engine(loc)
        self.migrated_from = dbm.retrying(loc, lambda: dbm.ensure_schema(self.engine, loc))
        if loc.sqlite_file is not None:
            for suffix in ("-wal", "-shm"):
                p = loc.sqlite_file.with_name(loc.sqlite_file.name + suffix)
                if p.exists() and p.stat().st_mode & 0o077:
                    p.chmod(0o600)

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> "Record":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- transactions ------------------------------------------------------------------------------
    def _read(self, fn: Callable[[Session], Any]) -> Any:
        def once():
            with Session(self.engine) as s:
                return fn(s)
        return dbm.retrying(self.loc, once)

    def _write(self, fn: Callable[[Session], Any]) -> Any:
        """``fn`` in one write transaction (queued behind other writers), run again if it lost a race."""
        def once():
            with Session(self.engine.execution_options(write=True)) as s, s.begin():
                if self.engine.dialect.name == "postgresql":
                    s.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": dbm.PG_LOCK})
                return fn(s)
        return dbm.retrying(self.loc, once)

    def _audit(self, s: Session, action: str, patient: str | None, **detail) -> None:
        last = s.execute(select(Audit.hash).order_by(Audit.id.desc()).limit(1)).scalar()
        prev = last or GENESIS
        at = _now()
        d = json.dumps(detail, sort_keys=True, default=str)
        actor = _actor()
        s.add(Audit(at=at, actor=actor, action=action, patient=patient, detail=d, prev_hash=prev,
                    hash=chain_hash(prev, at, actor, action, patient, d)))

    def _patient(self, s: Session, pid: str) -> Patient:
        p = s.execute(select(Patient).where(Patient.pid == pid)).scalar_one_or_none()
        if p is None:
            n = s.execute(select(func.count(Patient.id))).scalar()
            near = s.execute(select(Patient.pid).where(func.lower(Patient.pid) == pid.lower())).scalar()
            hint = f"; did you mean {near!r}?" if near else \
                f" ({n} patient(s) in the record; 'ankle-ocp patient list' shows them, 'patient add' adds one)"
            raise BadInput(f"no patient {pid!r} in the record {self.loc.shown}{hint}", where="patient id")
        return p

    def _file(self, s: Session, sha: str, size: int) -> None:
        if s.get(StoredFile, sha) is None:
            s.add(StoredFile(sha256=sha, size=size, created_at=_now()))

    # --- patients ----------------------------------------------------------------------------------
    def add_patient(self, pid: str, side: str, notes: str = "", rom: Rom | None = None,
                    when: dt.datetime | None = None) -> PatientInfo:
        """A new patient; ``rom``: measured at intake, at ``when`` (default now)."""
        check_pid(pid)
        check_side(side)
        if len(notes) > MAX_NOTES:
            raise BadInput(f"at most {MAX_NOTES} characters, got {len(notes)}", where="--notes")

        def tx(s: Session):
            if s.execute(select(Patient.id).where(Patient.pid == pid)).first() is not None:
                raise BadInput(f"patient {pid!r} is already in the record (ids are unique; 'ankle-ocp patient "
                               f"show {pid}' shows it)", where="ID")
            p = Patient(pid=pid, side=side, notes=notes, created_at=_now())
            s.add(p)
            s.flush()
            if rom is not None:
                s.add(RomMeasure(patient_id=p.id, visit_id=None, df=rom.df, pf=rom.pf, inv=rom.inv, ev=rom.ev,
                                 measured_at=_utc(when) if when else _now(), source="intake"))
            self._audit(s, "patient add", pid, side=side, rom=rom.text() if rom else None)
        self._write(tx)
        return self.patient(pid)

    def _info(self, s: Session, p: Patient) -> PatientInfo:
        n = s.execute(select(func.count(Visit.id)).where(Visit.patient_id == p.id)).scalar()
        return PatientInfo(p.pid, p.side, p.notes, _utc(p.created_at), int(n), self._current_rom(s, p))

    def patient(self, pid: str) -> PatientInfo:
        check_pid(pid)
        return self._read(lambda s: self._info(s, self._patient(s, pid)))

    def patients(self, contains: str | None = None, limit: int | None = None) -> list[PatientInfo]:
        def tx(s: Session):
            q = select(Patient).order_by(Patient.pid)
            if contains:
                q = q.where(Patient.pid.contains(contains))
            if limit:
                q = q.limit(limit)
            rows = s.execute(q).scalars().all()
            counts = dict(s.execute(select(Visit.patient_id, func.count(Visit.id)).group_by(Visit.patient_id)
                                    .where(Visit.patient_id.in_([p.id for p in rows]))).all()) if rows else {}
            return [PatientInfo(p.pid, p.side, p.notes, _utc(p.created_at), int(counts.get(p.id, 0)),
                                self._current_rom(s, p)) for p in rows]
        return self._read(tx)

    # --- the ROM ---------------------------------------------------------------------------------
    def _current_rom(self, s: Session, p: Patient) -> Rom | None:
        r = s.execute(select(RomMeasure).where(RomMeasure.patient_id == p.id)
                      .order_by(RomMeasure.measured_at.desc(), RomMeasure.id.desc()).limit(1)).scalar()
        return _rom_of(r) if r is not None else None

    def current_rom(self, pid: str) -> Rom | None:
        """The ROM measured last (intake or a visit); None if none was ever entered."""
        check_pid(pid)
        return self._read(lambda s: self._current_rom(s, self._patient(s, pid)))

    def record_rom(self, pid: str, rom: Rom, visit: int | None = None, when: dt.datetime | None = None) -> None:
        """A ROM measured on the patient (at visit ``visit``, or now)."""
        check_pid(pid)

        def tx(s: Session):
            p = self._patient(s, pid)
            v = None
            if visit is not None:
                v = s.execute(select(Visit).where(Visit.patient_id == p.id, Visit.number == visit)).scalar()
                if v is None:
                    raise BadInput(f"patient {pid} has no visit {visit}", where="--visit")
            at = _utc(when) if when else (_utc(v.date) if v is not None else _now())
            s.add(RomMeasure(patient_id=p.id, visit_id=v.id if v else None, df=rom.df, pf=rom.pf, inv=rom.inv,
                             ev=rom.ev, measured_at=at, source="visit"))
            self._audit(s, "rom", pid, rom=rom.text(), visit=visit)
        self._write(tx)

    # --- models ----------------------------------------------------------------------------------
    @staticmethod
    def _ref(i: Identification, number: int) -> ModelRef:
        return ModelRef(i.id, number, i.name, i.model_hash, i.model_sha256,
                        (i.ttj_theta_z_deg, i.ttj_theta_y_deg, i.stj_phi_z_deg, i.stj_phi_y_deg),
                        (i.ttj_ci95_deg, i.stj_ci95_deg), bool(i.accepted))

    def _latest_model(self, s: Session, p: Patient) -> ModelRef | None:
        row = s.execute(select(Identification, Visit.number).join(Visit, Visit.id == Identification.visit_id)
                        .where(Identification.patient_id == p.id, Identification.accepted.is_(True))
                        .order_by(Visit.date.desc(), Identification.id.desc()).limit(1)).first()
        return self._ref(row[0], row[1]) if row else None

    def latest_model(self, pid: str) -> ModelRef | None:
        """The patient's latest accepted identification (of the latest visit that has one)."""
        check_pid(pid)
        return self._read(lambda s: self._latest_model(s, self._patient(s, pid)))

    def identification(self, pid: str, model: PatientModel) -> ModelRef | None:
        """This patient's latest identification of ``model`` (by its model hash); None if the record has none."""
        check_pid(pid)
        mhash = model_hash(model)

        def tx(s: Session) -> ModelRef | None:
            p = self._patient(s, pid)
            row = s.execute(select(Identification, Visit.number).join(Visit, Visit.id == Identification.visit_id)
                            .where(Identification.patient_id == p.id, Identification.model_hash == mhash)
                            .order_by(Identification.id.desc()).limit(1)).first()
            return self._ref(row[0], row[1]) if row else None
        return self._read(tx)

    def model_path(self, ref: ModelRef) -> Path:
        return self.store.path(ref.sha256)

    # --- saved protocols -----------------------------------------------------------------------------
    def save_protocol(self, pid: str, name: str, text: str) -> ProtocolRef:
        """Save PROTOCOL.toml ``text`` as the patient's protocol ``name`` (a new version of it if the
        name is taken). Refused (BadInput naming the field, nothing stored) unless it is a valid
        protocol whose ROM and every target lie inside the patient's current ROM in the record."""
        check_pid(pid)
        if not PROTOCOL_NAME.match(str(name)):
            raise BadInput(f"expected a name of letters, digits, '-' or '_' (at most 40), got {name!r}",
                           where="protocol name")
        data = text.encode("utf-8")
        if len(data) > MAX_PROTOCOL_BYTES:
            raise BadInput(f"at most {MAX_PROTOCOL_BYTES // 1024} KiB, got {len(data) // 1024} KiB", where="protocol")
        source = f"protocol {name}"
        d = parse_toml(data, source, "protocol")
        Protocol.from_dict(d, source=source)                      # valid on its own terms
        rom = self.current_rom(pid)
        if rom is None:
            raise BadInput(f"patient {pid} has no ROM in the record: enter the measured ROM first; nothing saved",
                           where="rom_deg")
        own = d.get("rom_deg", {})
        for k, w in (("df", "DF"), ("pf", "PF"), ("inv", "INV"), ("ev", "EV")):
            if float(own[k]) > getattr(rom, k) + 1e-9:
                raise BadInput(f"{own[k]:g} is wider than patient {pid}'s current ROM in the record ({w} "
                               f"{getattr(rom, k):g} deg): nothing saved", file=source, where=f"rom_deg.{k}")
        # every target inside the record's ROM: the protocol's own check, with the record's ROM
        Protocol.from_dict({**d, "rom_deg": {"df": rom.df, "pf": rom.pf, "inv": rom.inv, "ev": rom.ev}}, source=source)
        return self._add_protocol(pid, name, data, rom)

    def _add_protocol(self, pid: str, name: str, data: bytes, rom: Rom | None) -> ProtocolRef:
        """Store ``data`` and its row (``rom``: the ROM it was checked against, which must still be the
        patient's current one; None: an imported version, checked when it was first saved)."""
        sha = self.store.put(data)

        def tx(s: Session) -> None:
            p = self._patient(s, pid)
            if rom is not None and self._current_rom(s, p) != rom:
                raise BadInput(f"patient {pid}'s ROM was changed meanwhile: check the protocol against it and save "
                               "again; nothing saved", where="rom_deg")
            self._file(s, sha, len(data))
            s.flush()                                             # the file's row before the row that refers to it
            s.add(ProtocolRecord(patient_id=p.id, name=name, sha256=sha, created_at=_now()))
            self._audit(s, "protocol save" if rom is not None else "protocol import", pid, name=name, sha256=sha)
        self._write(tx)
        return next(r for r in self.protocols(pid) if r.name == name)

    def protocols(self, pid: str) -> list[ProtocolRef]:
        """The patient's saved protocols by name (each its newest version)."""
        check_pid(pid)

        def tx(s: Session) -> list[ProtocolRef]:
            p = self._patient(s, pid)
            rows = s.execute(select(ProtocolRecord).where(ProtocolRecord.patient_id == p.id)
                             .order_by(ProtocolRecord.name, ProtocolRecord.id)).scalars().all()
            by: dict[str, list[ProtocolRecord]] = {}
            for r in rows:
                by.setdefault(r.name, []).append(r)
            return [ProtocolRef(n, v[-1].sha256, _utc(v[-1].created_at), len(v)) for n, v in by.items()]
        return self._read(tx)

    def protocol_path(self, pid: str, name: str) -> Path:
        """The stored PROTOCOL.toml of the patient's protocol ``name`` (its newest version)."""
        ref = next((r for r in self.protocols(pid) if r.name == name), None)
        if ref is None:
            raise BadInput(f"patient {pid} has no saved protocol {name!r}", where="protocol name")
        return self.store.path(ref.sha256)

    # --- a visit's files and runs ---------------------------------------------------------------------
    def visit_files(self, pid: str, number: int) -> dict[str, str]:
        """The files of visit ``number`` of ``pid``, each its latest version: name → sha256 (the bytes at
        :meth:`file_path`)."""
        check_pid(pid)

        def tx(s: Session) -> dict[str, str]:
            v = self._visit(s, self._patient(s, pid), number)
            return dict(s.execute(select(VisitFile.name, VisitFile.sha256).where(VisitFile.visit_id == v.id)
                                  .order_by(VisitFile.name, VisitFile.version)).all())   # the latest version last
        return self._read(tx)

    def file_path(self, sha: str) -> Path:
        """Where the store keeps the file of this sha256."""
        return self.store.path(sha)

    def visit_runs(self, pid: str, number: int) -> list[RunRow]:
        """The runs of visit ``number`` of ``pid``, oldest first."""
        check_pid(pid)

        def tx(s: Session) -> list[RunRow]:
            v = self._visit(s, self._patient(s, pid), number)
            names = {sha: n for n, sha in s.execute(select(VisitFile.name, VisitFile.sha256)
                                                    .where(VisitFile.visit_id == v.id)).all()}
            rows = s.execute(select(RunRecord).where(RunRecord.visit_id == v.id).order_by(RunRecord.id)).scalars().all()
            return [RunRow(names.get(r.log_sha256), r.log_sha256, r.outcome, r.stop_reason, r.reps_done, r.exercise_s,
                           r.rms_tracking_deg, r.closest_past_deg, _utc(r.created_at)) for r in rows]
        return self._read(tx)

    def _visit(self, s: Session, p: Patient, number: int) -> Visit:
        v = s.execute(select(Visit).where(Visit.patient_id == p.id, Visit.number == int(number))).scalar()
        if v is None:
            raise BadInput(f"patient {p.pid} has no visit {number} in the record", where="visit")
        return v

    # --- registration ------------------------------------------------------------------------------
    def register_session_folder(self, pid: str, folder: str | Path, rom: Rom | None = None,
                                date: dt.datetime | None = None, files: dict[str, Path] | None = None,
                                names: tuple[str, ...] = KEPT_FILES) -> Registration:
        """Register a session folder as one visit of ``pid`` (again: only what is new in it).

        The folder's acquisition files (or, without any, its model) identify the visit; every kept
        file (:data:`KEPT_FILES`) is stored; its sessions, models, plan and run log become rows.
        ``rom``: the ROM measured at this visit (else the patient's current one is used for the
        envelope figures); ``files``: files made elsewhere standing for the folder's (see
        :func:`read_folder`); ``names``: only these of the folder's files."""
        check_pid(pid)
        patient = self.patient(pid)
        c = read_folder(folder, patient, rom, date, files, names)
        later = [p for p in run_logs(c.root) if p.name != RUN_LOG] if RUN_LOG in names and not files else []
        if later and PLAN not in c.present:
            raise BadInput(f"{later[0].name} is a run log, and this folder has no {PLAN} it ran: not registered",
                           file=str(later[0]))
        facts = [{RUN_LOG: _run_facts(p, c.run_model, c.plan_rom)} for p in later]     # read before anything is stored
        reg = self.register_contents(c, rom)
        for p, f in zip(later, facts):
            more = self._register_later_run(c, p, f)
            reg = replace(reg, further=reg.further + ([f"{p.name} (run_log.csv version {more.versions[RUN_LOG]})"]
                                                      if more.added else []))
        return reg

    def _register_later_run(self, c: "FolderContents", log: Path, facts: dict[str, dict]) -> Registration:
        """A further run log of the folder ``c`` (run_log-2.csv, ...: the console names later runs so) as
        another run of the folder's plan: the next version of its run_log.csv."""
        def find(s: Session, p: Patient) -> Visit | None:
            return s.execute(select(Visit).where(Visit.patient_id == p.id, Visit.digest == c.digest)).scalar()

        def plan_of(s: Session) -> int | None:
            v = find(s, self._patient(s, c.pid))
            return None if v is None else s.execute(
                select(PlanRecord.id).where(PlanRecord.visit_id == v.id, PlanRecord.plan_sha256 == c.shas[PLAN])
                .order_by(PlanRecord.id.desc()).limit(1)).scalar()
        return self._register(c.pid, find, None, {RUN_LOG: log.read_bytes()}, facts, str(log), "run",
                              plan_id=self._read(plan_of), new_run=True, file=log.name)

    def register_contents(self, c: "FolderContents", rom: Rom | None = None) -> Registration:
        """Store the files of ``c`` (read and checked by :func:`read_folder`) and write its rows in
        one transaction with its audit entry."""
        def find(s: Session, p: Patient) -> Visit | None:
            return s.execute(select(Visit).where(Visit.patient_id == p.id, Visit.digest == c.digest)).scalar()

        def make(s: Session, p: Patient) -> Visit:
            number = (s.execute(select(func.max(Visit.number)).where(Visit.patient_id == p.id)).scalar() or 0) + 1
            v = Visit(patient_id=p.id, number=number, date=c.when, folder=str(c.root.resolve()), digest=c.digest,
                      created_at=_now())
            s.add(v)
            s.flush()
            return v
        return self._register(c.pid, find, make, {n: c.blobs[n] for n in c.present}, c.facts, str(c.root),
                              "register", rom=rom, folder=str(c.root.resolve()))

    def register_plan(self, pid: str, plan_path: str | Path, protocol: str | Path | None = None) -> Registration:
        """Register a plan made for ``pid`` (with its summary and ``protocol``) as a plan of the visit
        that identified its model (by the summary's model hash, checked against the CSV's samples)."""
        check_pid(pid)
        plan_path = Path(plan_path)
        _, _, pf = _plan_facts(plan_path)
        blobs = {PLAN: plan_path.read_bytes(), SUMMARY: summary_path(plan_path).read_bytes()}
        if protocol is not None:
            blobs[PROTOCOL] = Path(protocol).read_bytes()

        def find(s: Session, p: Patient) -> Visit:
            v = s.execute(select(Visit).join(Identification, Identification.visit_id == Visit.id)
                          .where(Identification.patient_id == p.id, Identification.model_hash == pf["model_hash"])
                          .order_by(Identification.id.desc()).limit(1)).scalar()
            if v is None:
                raise BadInput(f"the plan's model is not one of patient {pid}'s identifications in the record "
                               f"(register its session folder: 'ankle-ocp db import DIR --patient {pid}')",
                               file=str(plan_path))
            return v
        return self._register(pid, find, None, blobs, {PLAN: pf}, str(plan_path), "plan")

    def register_run(self, pid: str, plan_id: int, log_path: str | Path, model: PatientModel | None,
                     rom: Rom | None) -> Registration:
        """Register the log of a run of the registered plan ``plan_id`` (``guard_run``'s) as a run of
        that plan's visit; its closest approach computed against ``rom`` (the ROM that guarded it)
        about ``model``'s axes. A log made again (another run) is the next version of run_log.csv."""
        check_pid(pid)
        log_path = Path(log_path)
        facts = {RUN_LOG: _run_facts(log_path, model, rom)}

        def find(s: Session, p: Patient) -> Visit:
            plan = s.get(PlanRecord, plan_id)
            if plan is None or plan.patient_id != p.id:
                raise BadInput(f"plan {plan_id} is not a plan of patient {pid} in the record", file=str(log_path))
            return s.get(Visit, plan.visit_id)
        return self._register(pid, find, None, {RUN_LOG: log_path.read_bytes()}, facts, str(log_path), "run",
                              plan_id=plan_id, new_run=True)

    def register_refinement(self, pid: str, plan_id: int, model_path: str | Path) -> Registration:
        """Register a therapy run's refinement of the model (``model_refined.json``, written by
        identify of the visit's sessions and the run's log) in the visit of the plan ``plan_id``
        (``guard_run``'s): the patient's next model when its verdict is 'accepted'; kept, flagged, and
        not the latest accepted model when the data disagree (or it is no better). Each run's
        refinement is the next version of the name."""
        check_pid(pid)
        model_path = Path(model_path)
        m, f = _model_facts(model_path)
        info = self.patient(pid)
        if m.side != info.side:
            raise BadInput(f"is a model of a {m.side} foot; patient {pid} is recorded with the {info.side} foot: not "
                           "registered", file=str(model_path))
        f["accepted"] = accepted_model(REFINED, m)

        def find(s: Session, p: Patient) -> Visit:
            plan = s.get(PlanRecord, plan_id)
            if plan is None or plan.patient_id != p.id:
                raise BadInput(f"plan {plan_id} is not a plan of patient {pid} in the record", file=str(model_path))
            return s.get(Visit, plan.visit_id)
        return self._register(pid, find, None, {REFINED: model_path.read_bytes()}, {REFINED: f}, str(model_path),
                              "refinement", verdict=(m.extra.get("refinement") or {}).get("verdict"))

    def _versions(self, s: Session, v: Visit) -> dict[str, list[tuple[int, str]]]:
        """Every version of every file of visit ``v``: name -> [(version, sha256)], oldest first."""
        out: dict[str, list[tuple[int, str]]] = {}
        for name, version, sha in s.execute(select(VisitFile.name, VisitFile.version, VisitFile.sha256)
                                            .where(VisitFile.visit_id == v.id)
                                            .order_by(VisitFile.name, VisitFile.version)).all():
            out.setdefault(name, []).append((version, sha))
        return out

    def _placement(self, s: Session, v: Visit, shas: dict[str, str], facts: dict[str, dict], where: str,
                   new_run: bool) -> tuple[dict[str, int], list[str]]:
        """(the names of ``shas`` new to visit ``v`` -> their version, the names already there);
        refuse (BadInput) a changed recording: a session or pattern, or a run log with its start."""
        have = self._versions(s, v)
        add: dict[str, int] = {}
        already: list[str] = []
        for n, sha in shas.items():
            vers = have.get(n, [])
            if any(x == sha for _, x in vers):
                already.append(n)
                continue
            if vers and (n in FIXED_NAMES or (n == RUN_LOG and not new_run and
                                              not self._another_run(s, v, [x for _, x in vers], facts.get(n, {})))):
                why = "; a log made by another run has a start of its own" if n == RUN_LOG else ""
                raise BadInput(f"{n} differs from the {n} registered for visit {v.number} (recorded files are never "
                               f"replaced{why}): register the changed folder under another name", file=where)
            add[n] = vers[-1][0] + 1 if vers else 1
        return add, already

    @staticmethod
    def _another_run(s: Session, v: Visit, shas: list[str], facts: dict) -> bool:
        """A changed run log is another run when it and every registered one carry a start, all different."""
        started = facts.get("started_at")
        if started is None:
            return False
        earlier = s.execute(select(RunRecord.started_at).where(RunRecord.visit_id == v.id,
                                                               RunRecord.log_sha256.in_(shas))).scalars().all()
        return bool(earlier) and all(t is not None and _utc(t) != _utc(started) for t in earlier)

    def _register(self, pid: str, find: Callable[[Session, Patient], Visit | None],
                  make: Callable[[Session, Patient], Visit] | None, blobs: dict[str, bytes], facts: dict[str, dict],
                  where: str, action: str, rom: Rom | None = None, plan_id: int | None = None, new_run: bool = False,
                  **detail) -> Registration:
        """Store ``blobs`` (file name in the session folder -> bytes) and add them with their rows to the
        visit ``find`` gives (``make`` makes it when there is none), in one transaction with its audit
        entry; refusals come before anything is stored."""
        shas = {n: sha256_bytes(b) for n, b in blobs.items()}

        def visit(s: Session, p: Patient) -> Visit | None:
            v = find(s, p)
            if v is None and make is None:
                raise BadInput(f"no visit of patient {pid} to register this in", file=where)
            return v

        def planned(s: Session) -> dict[str, int] | None:
            v = visit(s, self._patient(s, pid))
            return None if v is None else self._placement(s, v, shas, facts, where, new_run)[0]
        todo = self._read(planned)                       # refused before anything is stored
        self.store.put_many((shas[n], blobs[n]) for n in (blobs if todo is None else todo))   # the bytes first

        def tx(s: Session) -> Registration:
            p = self._patient(s, pid)
            v = visit(s, p)
            new = v is None
            if new:
                v = make(s, p)
            add, already = self._placement(s, v, shas, facts, where, new_run)
            reg = Registration(pid, v.number, new, list(add), already, dict(add))
            same = rom is not None and s.execute(select(RomMeasure.id).where(
                RomMeasure.visit_id == v.id, RomMeasure.df == rom.df, RomMeasure.pf == rom.pf,
                RomMeasure.inv == rom.inv, RomMeasure.ev == rom.ev)).first() is not None
            if rom is not None and not same:
                s.add(RomMeasure(patient_id=p.id, visit_id=v.id, df=rom.df, pf=rom.pf, inv=rom.inv, ev=rom.ev,
                                 measured_at=_measured_at(_utc(v.date)), source="visit"))
            if not add and (rom is None or same):
                return reg
            now = _now()
            base = {"patient_id": p.id, "visit_id": v.id, "created_at": now}
            run_plan = plan_id
            for n, version in add.items():
                self._file(s, shas[n], len(blobs[n]))
                s.add(VisitFile(visit_id=v.id, name=n, version=version, sha256=shas[n], added_at=now))
            s.flush()                                    # the files first: the rows below refer to them
            for n in add:
                if n in SESSION_NAMES:
                    s.add(Acquisition(**base, session_sha256=shas[n], name=n, **facts[n]))
                elif n in MODEL_NAMES:
                    s.add(Identification(**base, model_sha256=shas[n], name=n, **facts[n]))
            if PLAN in shas and (PLAN in add or SUMMARY in add):     # a plan is its samples with its summary
                rec = PlanRecord(**base, plan_sha256=shas[PLAN], summary_sha256=shas[SUMMARY],
                                 protocol_sha256=shas.get(PROTOCOL), **facts[PLAN])
                s.add(rec)
                s.flush()
                run_plan = run_plan or rec.id
            if RUN_LOG in add:
                if run_plan is None and PLAN in shas:
                    run_plan = s.execute(select(PlanRecord.id).where(PlanRecord.visit_id == v.id,
                                                                     PlanRecord.plan_sha256 == shas[PLAN])
                                         .order_by(PlanRecord.id.desc()).limit(1)).scalar()
                s.add(RunRecord(**base, plan_id=run_plan, log_sha256=shas[RUN_LOG], **facts[RUN_LOG]))
            later = {n: k for n, k in add.items() if k > 1}
            self._audit(s, action, pid, visit=v.number, files={n: shas[n] for n in add}, rom=rom.text() if rom else None,
                        **({"versions": later} if later else {}), **detail)
            return reg
        return self._write(tx)

    # --- the guard ---------------------------------------------------------------------------------
    def guard_run(self, pid: str, plan_path: str | Path, model: PatientModel, model_named: bool = False) -> GuardResult:
        """Refuse (BadInput, exit 2) to run ``plan_path`` on patient ``pid`` unless the record says:
        the plan (by its samples, hashed here) is registered for this patient; its model is the
        patient's latest accepted one (or, ``model_named``, one of this patient's identifications)
        and is the model given; neither the summary's ROM nor the plan's joint angles go beyond the
        patient's current ROM in the record. Returns the record's ROM, the one ``run`` must guard
        the motion with."""
        check_pid(pid)
        plan_path = Path(plan_path)
        plan = read_plan(plan_path)
        phash = samples_hash(plan)
        mhash = model_hash(model)
        sp = summary_path(plan_path)
        summary = _read_json(sp) if sp.is_file() else None

        def tx(s: Session) -> GuardResult:
            p = self._patient(s, pid)
            rows = s.execute(select(PlanRecord, Patient.pid).join(Patient, Patient.id == PlanRecord.patient_id)
                             .where(PlanRecord.plan_hash == phash).order_by(PlanRecord.id)).all()
            mine = [r for r, owner in rows if owner == pid]
            if not mine:
                others = sorted({owner for _, owner in rows})
                if others:
                    raise BadInput(f"this plan was made for patient {others[0]}, not for {pid}: nothing was moved",
                                   file=str(plan_path))
                raise BadInput(f"this plan is not in the record for patient {pid} (plan with 'ankle-ocp plan --patient "
                               f"{pid}', or register its folder with 'ankle-ocp db import'): nothing was moved",
                               file=str(plan_path))
            rec = mine[-1]
            if p.side != model.side:
                raise BadInput(f"the model is of a {model.side} foot; patient {pid} is recorded with the {p.side} foot",
                               file=str(plan_path))
            if rec.model_hash != mhash:
                raise BadInput(f"the plan was made for another model than the one given (model_hash "
                               f"{rec.model_hash[:19]}... in the record): re-plan", file=str(plan_path))
            latest = self._latest_model(s, p)
            if latest is None:
                raise BadInput(f"patient {pid} has no accepted identification in the record: identify first",
                               file=str(plan_path))
            if latest.model_hash != mhash:
                known = s.execute(select(Identification, Visit.number).join(Visit, Visit.id == Identification.visit_id)
                                  .where(Identification.patient_id == p.id, Identification.model_hash == mhash)
                                  .order_by(Identification.id.desc())).first()
                if known is None:
                    raise BadInput(f"the plan's model is not one of patient {pid}'s identifications in the record: "
                                   "nothing was moved", file=str(plan_path))
                if not model_named:
                    raise BadInput(f"the plan's model ({known[0].name} of visit {known[1]}) is not patient {pid}'s "
                                   f"latest accepted one ({latest.name} of visit {latest.visit}): re-plan from it, "
                                   "or name the older model with --model to run it anyway", file=str(plan_path))
                latest = self._ref(known[0], known[1])
            rom = self._current_rom(s, p)
            if rom is None:
                raise BadInput(f"patient {pid} has no ROM in the record ('ankle-ocp patient rom {pid} DF,PF,INV,EV' "
                               "enters the one measured today): nothing was moved", file=str(plan_path))
            planned = Rom(rec.rom_df, rec.rom_pf, rec.rom_inv, rec.rom_ev)
            claims = [("the plan's recorded ROM", planned)]
            if isinstance(summary, dict):
                try:
                    claims.append((f"{sp.name}'s ROM", _summary_rom(summary, sp)))
                except BadInput:
                    pass
            for what, r in claims:
                wide = [(w, a, b) for w, a, b in zip(("DF", "PF", "INV", "EV"), (r.df, r.pf, r.inv, r.ev),
                                                      (rom.df, rom.pf, rom.inv, rom.ev)) if a > b + 1e-9]
                if wide:
                    w, a, b = wide[0]
                    raise BadInput(f"{what} {w} {a:g} deg is wider than patient {pid}'s current ROM in the record "
                                   f"({w} {b:g} deg, ROM {rom.text()}): re-plan with 'ankle-ocp plan --patient {pid}'; "
                                   "nothing was moved", file=str(plan_path))
            s_df, s_inv = model.clinical_signs()
            a, b = s_df * plan.alpha_deg, s_inv * plan.beta_deg
            over = np.column_stack([a - rom.df, -a - rom.pf, b - rom.inv, -b - rom.ev])
            k, i = np.unravel_index(int(np.argmax(over)), over.shape)
            if over[k, i] > JOINT_TOL_DEG:
                w, lim = (("DF", rom.df), ("PF", rom.pf), ("INV", rom.inv), ("EV", rom.ev))[i]
                raise BadInput(f"the plan reaches {w} {lim + over[k, i]:.2f} deg at t = {plan.t[k]:.2f} s, beyond patient "
                               f"{pid}'s current ROM in the record ({w} {lim:g} deg): nothing was moved",
                               file=str(plan_path))
            return GuardResult(rom, rec.id, latest)
        return self._read(tx)

    # --- reading back ------------------------------------------------------------------------------
    def visits(self, pid: str) -> list[VisitRow]:
        """Every visit of ``pid`` in date order, with what was made at it (a few queries, by index)."""
        check_pid(pid)

        def tx(s: Session) -> list[VisitRow]:
            p = self._patient(s, pid)
            vs = s.execute(select(Visit).where(Visit.patient_id == p.id).order_by(Visit.date, Visit.number)).scalars().all()
            roms = s.execute(select(RomMeasure).where(RomMeasure.patient_id == p.id)
                             .order_by(RomMeasure.measured_at, RomMeasure.id)).scalars().all()
            ids = s.execute(select(Identification).where(Identification.patient_id == p.id,
                                                         Identification.accepted.is_(True))
                            .order_by(Identification.id)).scalars().all()
            refined = s.execute(select(Identification).where(Identification.patient_id == p.id,
                                                             Identification.name == REFINED)
                                .order_by(Identification.id)).scalars().all()
            refined_by: dict[int, list[str]] = {}
            for i in refined:
                refined_by.setdefault(i.visit_id, []).append(
                    "accepted" if i.accepted else self._refinement_verdict(i.model_sha256))
            acq = s.execute(select(Acquisition.visit_id, func.count(Acquisition.id), func.sum(Acquisition.n_samples))
                            .where(Acquisition.patient_id == p.id).group_by(Acquisition.visit_id)).all()
            runs = s.execute(select(RunRecord).where(RunRecord.patient_id == p.id)).scalars().all()
            reports = s.execute(select(VisitFile).join(Visit, Visit.id == VisitFile.visit_id)
                                .where(Visit.patient_id == p.id, VisitFile.name == REPORT)
                                .order_by(VisitFile.version)).scalars().all()
            reports_by: dict[int, list[FileVersion]] = {}
            for f in reports:
                reports_by.setdefault(f.visit_id, []).append(FileVersion(f.name, f.version, f.sha256, _utc(f.added_at)))
            acq_by = {a[0]: (int(a[1]), int(a[2] or 0)) for a in acq}
            number = {v.id: v.number for v in vs}
            model_by = {i.visit_id: self._ref(i, number.get(i.visit_id, 0)) for i in ids}
            runs_by: dict[int, list[RunRecord]] = {}
            for r in runs:
                runs_by.setdefault(r.visit_id, []).append(r)
            out = []
            for v in vs:
                at = _utc(v.date)
                # the ROM measured at the visit, else the last one before it, else the first one entered
                in_force = ([r for r in roms if r.visit_id == v.id] or [r for r in roms if _utc(r.measured_at) <= at]
                            or roms[:1])
                rr = runs_by.get(v.id, [])
                rms = [r.rms_tracking_deg for r in rr if r.rms_tracking_deg is not None]
                peak = [r.peak_tracking_deg for r in rr if r.peak_tracking_deg is not None]
                past = [r.closest_past_deg for r in rr if r.closest_past_deg is not None]
                n_acq, n_samples = acq_by.get(v.id, (0, 0))
                out.append(VisitRow(v.number, at, v.folder, _rom_of(in_force[-1]) if in_force else None,
                                    model_by.get(v.id), n_acq, n_samples, len(rr), sum(r.reps_done for r in rr),
                                    sum(r.exercise_s for r in rr) / 60.0, max(rms) if rms else None,
                                    max(peak) if peak else None, max(past) if past else None,
                                    tuple(r.outcome for r in rr), tuple(reports_by.get(v.id, ())),
                                    tuple(refined_by.get(v.id, ()))))
            return out
        return self._read(tx)

    def _refinement_verdict(self, sha: str) -> str:
        """A refinement not accepted: its verdict, read from the stored model ('flagged' if unreadable)."""
        try:
            return refinement_flag(PatientModel.load(self.store.path(sha))) or "flagged"
        except (BadInput, OSError):
            return "flagged"

    def audit(self, pid: str | None = None, limit: int = 50) -> list[dict]:
        def tx(s: Session):
            q = select(Audit).order_by(Audit.id.desc()).limit(limit)
            if pid is not None:
                q = q.where(Audit.patient == pid)
            return [{"id": a.id, "at": _utc(a.at), "actor": a.actor, "action": a.action, "patient": a.patient,
                     "detail": json.loads(a.detail)} for a in s.execute(q).scalars().all()][::-1]
        return self._read(tx)

    def revision(self) -> str:
        return self._read(lambda s: s.execute(text("SELECT version_num FROM alembic_version")).scalar())

    # --- checking ----------------------------------------------------------------------------------
    def check(self) -> CheckReport:
        """Every stored file's hash, every reference, the audit chain, the database's own check."""
        def tx(s: Session):
            refs = set(s.execute(select(StoredFile.sha256)).scalars().all())
            for col in (VisitFile.sha256, Acquisition.session_sha256, Identification.model_sha256,
                        PlanRecord.plan_sha256, PlanRecord.summary_sha256, PlanRecord.protocol_sha256, RunRecord.log_sha256,
                        ProtocolRecord.sha256):
                refs |= {x for x in s.execute(select(col).distinct()).scalars().all() if x}
            prev, broken, n = GENESIS, None, 0
            for a in s.execute(select(Audit).order_by(Audit.id)).scalars():
                n += 1
                if broken is None and (a.prev_hash != prev or
                                       a.hash != chain_hash(a.prev_hash, a.at, a.actor, a.action, a.patient, a.detail)):
                    broken = a.id
                prev = a.hash
            if s.bind.dialect.name == "sqlite":
                integrity = s.execute(text("PRAGMA integrity_check")).scalar()
                fk = s.execute(text("PRAGMA foreign_key_check")).first()
                if integrity == "ok" and fk is not None:
                    integrity = f"foreign key check failed in table {fk[0]}"
            else:
                integrity = "ok"
            counts = (s.execute(select(func.count(Patient.id))).scalar(), s.execute(select(func.count(Visit.id))).scalar())
            rev = s.execute(text("SELECT version_num FROM alembic_version")).scalar()
            return refs, n, broken, integrity, counts, rev
        refs, n, broken, integrity, (np_, nv), rev = self._read(tx)
        st = self.store.check()
        names = set(self.store.names())
        return CheckReport(rev, int(np_), int(nv), st.files, tuple(sorted(refs - names)), st.bad,
                           len(names - refs), st.stale_tmp, n, broken, integrity)

    # --- export and import ---------------------------------------------------------------------------
    def export_patient(self, pid: str) -> tuple[dict, dict[str, bytes]]:
        """(the patient's rows as JSON-able data, the stored files they refer to by sha256)."""
        check_pid(pid)

        def tx(s: Session):
            p = self._patient(s, pid)
            vs = s.execute(select(Visit).where(Visit.patient_id == p.id).order_by(Visit.number)).scalars().all()
            versions = {v.id: s.execute(select(VisitFile).where(VisitFile.visit_id == v.id)
                                        .order_by(VisitFile.added_at, VisitFile.name, VisitFile.version)).scalars().all()
                        for v in vs}
            files = {k: {f.name: f.sha256 for f in sorted(fs, key=lambda f: f.version)} for k, fs in versions.items()}
            roms = s.execute(select(RomMeasure).where(RomMeasure.patient_id == p.id)
                             .order_by(RomMeasure.measured_at, RomMeasure.id)).scalars().all()
            number = {v.id: v.number for v in vs}
            protos = s.execute(select(ProtocolRecord).where(ProtocolRecord.patient_id == p.id)
                               .order_by(ProtocolRecord.id)).scalars().all()
            return {"patient": {"pid": p.pid, "side": p.side, "notes": p.notes, "created_at": _utc(p.created_at).isoformat()},
                    "visits": [{"number": v.number, "date": _utc(v.date).isoformat(), "folder": v.folder,
                                "files": files[v.id],
                                "versions": [{"name": f.name, "version": f.version, "sha256": f.sha256,
                                              "added_at": _utc(f.added_at).isoformat()} for f in versions[v.id]]}
                               for v in vs],
                    "roms": [{"visit": number.get(r.visit_id), "rom": _rom_of(r).text(), "source": r.source,
                              "measured_at": _utc(r.measured_at).isoformat()} for r in roms],
                    "protocols": [{"name": r.name, "sha256": r.sha256, "created_at": _utc(r.created_at).isoformat()}
                                  for r in protos]}
        data = self._read(tx)
        blobs = {}
        for v in data["visits"]:
            for f in v["versions"]:
                blobs[f["sha256"]] = self.store.read(f["sha256"])
        for r in data["protocols"]:
            blobs[r["sha256"]] = self.store.read(r["sha256"])
        return data, blobs

    def import_patient(self, data: dict, folder_of: Callable[[dict, dict[str, str]], Path],
                       blob_of: Callable[[str], bytes] | None = None) -> list[Registration]:
        """Add an exported patient: the patient (if new here), each visit from its files in the order
        they were registered (``folder_of(visit, files)`` lays the files, name -> sha256, out as a
        session folder; each registration of the exporting record is one such folder, so every
        version of a file comes in as the same version), the ROMs, the saved protocols (their bytes from
        ``blob_of``, each checked as a protocol). Visits and protocols already here are said, not doubled."""
        pt = data["patient"]
        pid = check_pid(pt["pid"])
        try:
            have = self.patient(pid)
        except BadInput:
            have = None
        if have is None:
            self.add_patient(pid, pt["side"], pt.get("notes", ""))
        elif have.side != pt["side"]:
            raise BadInput(f"patient {pid} is here with the {have.side} foot, the archive has the {pt['side']} foot: "
                           "not imported")
        out = []
        roms_by_visit: dict[int | None, list[dict]] = {}
        for r in data.get("roms", []):
            roms_by_visit.setdefault(r.get("visit"), []).append(r)
        for r in roms_by_visit.get(None, []):
            if have is None:
                self.record_rom(pid, Rom.parse(r["rom"]), when=dt.datetime.fromisoformat(r["measured_at"]))
        for v in data["visits"]:
            vr = roms_by_visit.get(v["number"], [])
            rom = Rom.parse(vr[-1]["rom"]) if vr else None
            date = dt.datetime.fromisoformat(v["date"])
            regs = [self.register_session_folder(pid, folder_of(v, files), rom=rom, date=date)
                    for files in registrations(v)]
            out.append(Registration(pid, regs[0].visit, regs[0].new_visit,
                                    [n for r in regs for n in r.added], regs[-1].already,
                                    {n: k for r in regs for n, k in r.versions.items()}))
        if blob_of is not None:
            have_protocols = set(self._read(lambda s: s.execute(
                select(ProtocolRecord.name, ProtocolRecord.sha256).join(Patient, Patient.id == ProtocolRecord.patient_id)
                .where(Patient.pid == pid)).all()))
            for r in data.get("protocols", []):
                if (r["name"], r["sha256"]) in have_protocols:
                    continue
                name, blob = r["name"], blob_of(r["sha256"])
                if not PROTOCOL_NAME.match(str(name)):
                    raise BadInput(f"protocol {name!r}: not a protocol name", where="protocols")
                Protocol.from_dict(parse_toml(blob, f"protocol {name}", "protocol"), source=f"protocol {name}")
                self._add_protocol(pid, name, blob, None)
        return out


def registrations(visit: dict) -> list[dict[str, str]]:
    """An exported visit's files as its registrations, in order: the folder after each (name -> sha256);
    an export without versions is one registration of its files."""
    versions = visit.get("versions")
    if not versions:
        return [dict(visit["files"])]
    steps: dict[str, dict[str, str]] = {}
    for f in sorted(versions, key=lambda f: (f["added_at"], f["version"])):
        steps.setdefault(f["added_at"], {})[f["name"]] = f["sha256"]
    out, now = [], {}
    for step in steps.values():
        now = {**now, **step}
        out.append(dict(now))
    return out


def open_record(url: str | None = None, store: str | None = None) -> Record:
    """The record at ``url`` (``--db``; else ``$ANKLE_OCP_DB``; else SQLite in the state folder),
    created or migrated to the newest schema."""
    return Record(dbm.locate(url, store))
