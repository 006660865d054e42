"""The planning stage: a therapy protocol planned about the patient model's axes (PLAN.csv and its
summary beside it, bound to the model, the ROM and the rig by hashes that ``run`` checks)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ankle_ocp.app.pipeline.common import QUIET, Controls
from ankle_ocp.app.session_folder import default_output, folder_protocol, standard_input
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.plan import Plan, samples_hash, summary_path, write_plan, write_summary
from ankle_ocp.formats.rom_assessment import accepted_rom, read_assessment
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, check_physical, model_hash
from trajectories.planner import plan_protocol
from trajectories.plot import plot_plan
from trajectories.protocol import DEFAULT_PROTOCOL, Protocol


@dataclass(frozen=True)
class PlanRequest:
    """What to plan: ``protocol`` (PROTOCOL.toml; None: a session folder's protocol.toml, else the
    built-in protocol) for ``model`` (MODEL.json or a session folder) on the rig of ``rig_config``
    (RIG.toml; None: built-in limits) into ``out`` (PLAN.csv or a folder; None: the model's session
    folder); ``plot``: also a PNG of the plan; ``rom_from``: an accepted rom assessment
    (``ankle-ocp rom``) whose measured directions replace the protocol's ROM."""

    model: str | Path
    out: str | Path | None = None
    protocol: str | Path | None = None
    rig_config: str | None = None
    plot: str | None = None
    rom_from: str | Path | None = None
    force: bool = False
    controls: Controls = QUIET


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
    if req.rom_from is not None:
        src = str(req.rom_from)
        protocol = protocol.with_rom(accepted_rom(read_assessment(src), protocol.rom, src), src)
    limits = RigLimits.load(req.rig_config)
    p = plan_protocol(model, protocol, limits)
    p.summary["model"] = model_path
    p.summary["rig"] = str(req.rig_config) if req.rig_config else "built-in defaults"
    if req.rom_from is not None:
        p.summary["rom_from"] = str(req.rom_from)
    write_plan(p, out)
    write_summary(p, summary_path(out))
    files = [out, summary_path(out)]
    if folder is not None:  # keep the protocol beside the plan, as the report expects
        proto_copy = folder / "protocol.toml"
        src = Path(protocol_path) if protocol_path else DEFAULT_PROTOCOL
        if not proto_copy.exists() or (req.force and proto_copy.resolve() != src.resolve()):
            proto_copy.write_text(src.read_text())
            files.append(proto_copy)
    if req.plot:
        plot_plan(p, req.plot, model=model, rom=protocol.rom)
        files.append(Path(req.plot))
    for w in p.summary.get("warnings", []):
        ctl.warning(f"warning: {w}")
    return PlanResult(req, p, out, summary_path(out), model, model_path, protocol, tuple(files))
