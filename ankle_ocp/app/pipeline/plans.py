"""The planning stage: a therapy protocol planned about the patient model's axes (PLAN.csv and its
summary beside it, bound to the model, the ROM and the rig by hashes that ``run`` checks).

With a ``patient`` the ROM is the patient's current ROM in the record, not the protocol's: the
protocol's ``[rom_deg]`` is replaced by it and every end point beyond it brought to it (said, one
line each); the model must be the patient's (foot, ``patient_id``) and in the record (a session
folder not registered yet is registered first: its acquisition and models); the protocol planned
is the one written into the session folder, and the plan is registered as a plan of the visit that
identified its model."""
from __future__ import annotations

from dataclasses import dataclass
from hashlib import sha256
from pathlib import Path

from ankle_ocp.app.pipeline.common import QUIET, Controls
from ankle_ocp.app.pipeline.records import (PatientRef, Recorded, check_model_is_patients, record_rom, register,
                                            with_record)
from ankle_ocp.app.pipeline.sessions import set_aside
from ankle_ocp.app.session_folder import FILES, STAGED_FILES, TWO_STAGE_FILES, default_output, folder_protocol, standard_input
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.plan import Plan, samples_hash, summary_path, write_plan, write_summary
from ankle_ocp.formats.rom_assessment import accepted_rom, read_assessment
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, check_physical, model_hash
from ankle_ocp.rom import Rom
from trajectories.planner import plan_protocol
from trajectories.plot import plot_plan
from trajectories.protocol import DEFAULT_PROTOCOL, Protocol, write_protocol

#: a session folder's acquisition and its models: what the record must know before a plan is made from them
IDENTIFIED = (FILES["session"], FILES["model"]) + tuple(TWO_STAGE_FILES.values()) + tuple(STAGED_FILES.values())


@dataclass(frozen=True)
class PlanRequest:
    """What to plan: ``protocol`` (PROTOCOL.toml; None: a session folder's protocol.toml, else the
    built-in protocol) for ``model`` (MODEL.json or a session folder) on the rig of ``rig_config``
    (RIG.toml; None: built-in limits) into ``out`` (PLAN.csv or a folder; None: the model's session
    folder); ``plot``: also a PNG of the plan; ``rom_from``: an accepted rom assessment
    (``ankle-ocp rom``) whose measured directions replace the protocol's ROM; ``patient``: the ROM
    from the record, the plan registered (module docstring)."""

    model: str | Path
    out: str | Path | None = None
    protocol: str | Path | None = None
    rig_config: str | None = None
    plot: str | None = None
    rom_from: str | Path | None = None
    force: bool = False
    controls: Controls = QUIET
    patient: PatientRef | None = None


@dataclass(frozen=True)
class PlanResult:
    """The plan, where it and its summary were written, and what it is bound to."""

    request: PlanRequest
    plan: Plan
    path: Path
    summary_path: Path
    model: PatientModel
    model_path: str
    protocol: Protocol
    files: tuple[Path, ...]
    recorded: Recorded | None = None          #: with a patient: the plan's registration (or why it failed)

    @property
    def plan_hash(self) -> str:
        return samples_hash(self.plan)

    @property
    def model_hash(self) -> str:
        return model_hash(self.model)


def plan(req: PlanRequest) -> PlanResult:
    """Plan ``req`` and write the plan, its summary (and, into a session folder, the protocol)."""
    ctl = req.controls
    given = Path(req.model)
    model_path = str(standard_input(given, "model"))
    if req.patient is not None and given.is_dir():
        model_path = latest_in_folder(req.patient, given, model_path, ctl)
    protocol_path = folder_protocol(given, None if req.protocol is None else str(req.protocol))
    out_text = default_output(None if req.out is None else str(req.out), [given])
    out = Path(out_text)
    folder = None
    if out.is_dir() or out_text.endswith(("/", "\\")):
        folder = out                          # a session folder: standard names inside
        folder.mkdir(parents=True, exist_ok=True)
        out = folder / "plan.csv"
    outputs = [out, summary_path(out)] + ([Path(req.plot)] if req.plot else [])
    if not req.force:
        for o in outputs:
            if o.exists():
                raise BadInput("exists; pass --force to overwrite", file=str(o))
    if out.suffix.lower() != ".csv":
        raise BadInput("the plan must be a .csv file", file=str(out), where="--out")
    if req.plot and Path(req.plot).suffix.lower() != ".png":
        raise BadInput("the plot must be a .png file", file=req.plot, where="--plot")
    model = check_physical(PatientModel.load(model_path), model_path)
    for note in model.notes:
        ctl.warning(f"note: {model_path}: {note}")
    protocol = Protocol.load(protocol_path)
    src = Path(protocol_path) if protocol_path else DEFAULT_PROTOCOL
    given, src_kept = protocol, False
    if req.rom_from is not None:
        if req.patient is not None:
            raise BadInput(f"with a patient the ROM is the record's current ROM (register the accepted assessment "
                           f"in patient {req.patient.pid}'s record instead)", where="--rom-from")
        rom_src = str(req.rom_from)
        protocol = protocol.with_rom(accepted_rom(read_assessment(rom_src), protocol.rom, rom_src), rom_src)
    if req.patient is not None:
        protocol, src_kept = for_patient(req.patient, model, model_path, protocol, src, ctl)
    changed = protocol.to_dict() != given.to_dict()
    if changed and folder is not None and (folder / "protocol.toml").exists() and not req.force \
            and (folder / "protocol.toml").resolve() != src.resolve():
        raise BadInput("exists; pass --force to overwrite (the protocol planned for the patient's ROM is written "
                       "there)", file=str(folder / "protocol.toml"))
    limits = RigLimits.load(req.rig_config)
    p = plan_protocol(model, protocol, limits)
    p.summary["model"] = model_path
    p.summary["rig"] = str(req.rig_config) if req.rig_config else "built-in defaults"
    if req.rom_from is not None:
        p.summary["rom_from"] = str(req.rom_from)
    write_plan(p, out)
    write_summary(p, summary_path(out))
    files = [out, summary_path(out)]
    proto_copy = None
    if folder is not None:  # keep the protocol beside the plan, as the report expects
        proto_copy = folder / "protocol.toml"
        if changed:                          # the protocol as planned: the patient's ROM from the record
            if proto_copy.exists() and proto_copy.resolve() == src.resolve() and not src_kept:
                src = set_aside(proto_copy, "given")     # the clinician's file (not in the record) is kept beside
                files.append(src)
            why = (f"for patient {req.patient.pid}: [rom_deg] is the patient's current ROM in the record"
                   if req.patient is not None else f"[rom_deg] is the accepted ROM of {req.rom_from}")
            write_protocol(protocol, proto_copy, (f"the protocol of {src.name} {why}",))
            files.append(proto_copy)
        elif not proto_copy.exists() or (req.force and proto_copy.resolve() != src.resolve()):
            proto_copy.write_text(src.read_text())
            files.append(proto_copy)
    if req.plot:
        plot_plan(p, req.plot, model=model, rom=protocol.rom)
        files.append(Path(req.plot))
    for w in p.summary.get("warnings", []):
        ctl.warning(f"warning: {w}")
    recorded = None
    if req.patient is not None:
        recorded = register(req.patient, "the plan", out.parent,
                            lambda rec: rec.register_plan(req.patient.pid, out, proto_copy))
    return PlanResult(req, p, out, summary_path(out), model, model_path, protocol, tuple(files), recorded)


def latest_in_folder(patient: PatientRef, folder: Path, default: str, ctl: Controls) -> str:
    """With a patient and a session folder: its run's refinement (model_refined.json) when the record
    holds it as the patient's latest accepted model, else ``default`` (the folder's model.json)."""
    refined = folder / FILES["model_refined"]
    if not refined.is_file():
        return default
    latest = with_record(patient, lambda rec: rec.latest_model(patient.pid))
    if latest is None or latest.model_hash != model_hash(PatientModel.load(refined)):
        return default
    ctl.say(f"plan: patient {patient.pid}: from {refined}, the latest accepted model (the last run's refinement)")
    return str(refined)


def for_patient(patient: PatientRef, model: PatientModel, model_path: str, protocol: Protocol, src: Path,
                ctl: Controls) -> tuple[Protocol, bool]:
    """(``protocol`` within the patient's current ROM in the record (module docstring), whether the
    protocol file ``src`` is kept in the record's store); refused (exit 2) for a model of another
    patient or foot, one the record cannot place, a patient without a ROM."""
    def check(rec) -> tuple[Rom, bool]:
        info = rec.patient(patient.pid)
        check_model_is_patients(info, model, model_path)
        rom = record_rom(info, "nothing was planned")
        known = rec.identification(patient.pid, model)
        if known is None:
            folder = Path(model_path).parent
            if not any((folder / n).is_file() for n in IDENTIFIED if n.startswith("session")):
                raise BadInput(f"is not in the record for patient {patient.pid}, and its folder holds no session to "
                               f"register it from ('ankle-ocp db import DIR --patient {patient.pid}' registers its "
                               "session folder): nothing was planned", file=model_path)
            ctl.say(rec.register_session_folder(patient.pid, folder, names=IDENTIFIED).line())
            known = rec.identification(patient.pid, model)
            if known is None:
                raise BadInput(f"is not {folder}'s model.json: plan from the session folder's model",
                               file=model_path)
        latest = rec.latest_model(patient.pid)
        if latest is None or latest.model_hash != known.model_hash:
            ctl.warning(f"warning: {model_path} is not patient {patient.pid}'s latest accepted model"
                        + (f" ({latest.name} of visit {latest.visit})" if latest else "")
                        + ": 'ankle-ocp run' refuses this plan unless that model is named with --model")
        return rom, rec.store.has(sha256(src.read_bytes()).hexdigest())
    rom, kept = with_record(patient, check)
    within, notes = protocol.within(rom)
    ctl.say(f"plan: patient {patient.pid}: ROM {rom.text()} deg (DF,PF,INV,EV) from the record")
    for n in notes:
        ctl.warning(f"note: {n}")
    return within, kept
