"""The rom stage: the patient's passive range of motion as the rig measures it (end-feel, about the
model's axes), written as ``rom_assessment.json``; and a clinician's acceptance of that file.

:func:`rom` takes a :class:`RomRequest` and returns a :class:`RomResult` (how the measurement ended,
the directions measured, the file). The measurement is :func:`hil.rom_assess.assess_rom`, the file
:mod:`ankle_ocp.formats.rom_assessment`; the file becomes the protocol's ROM (``plan --rom-from``)
only after :func:`accept_rom`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

from ankle_ocp.app.cliutil import output_path
from ankle_ocp.app.pipeline.common import QUIET, Controls, Outcome, RigSpec, check_current_limit, connected, written
from ankle_ocp.app.session_folder import standard_input
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.rom_assessment import accept, assessment_dict, read_assessment, write_assessment
from ankle_ocp.model import PatientModel, check_physical, model_hash, today
from ankle_ocp.rom import Rom
from hil.base import Rig
from hil.executor import RunAborted
from hil.rom_assess import DEFAULT_CAP, DIRECTIONS, SPEED_DPS, RomAssessment, assess_rom
from hil.stream import OperatorStop

FILE_NAME = "rom_assessment.json"
#: faster than this the current would rise too late behind the foot's resistance (deg/s)
MAX_SPEED_DPS = 5.0


@dataclass(frozen=True)
class RomRequest:
    """What to measure: the foot of ``model`` (MODEL.json or a session folder) on ``rig`` (on the
    twin or the emulator the simulated foot is the model's side unless ``rig.side`` says), in
    ``directions`` (some of DF, PF, INV, EV, in that order), never past ``cap`` (deg), at
    ``speed_dps``; written to ``out`` (None: rom_assessment.json beside the model)."""

    model: str | Path
    rig: RigSpec
    out: str | Path | None = None
    cap: Rom = DEFAULT_CAP
    directions: tuple[str, ...] = DIRECTIONS
    speed_dps: float = SPEED_DPS
    current_limit_a: float | None = None
    force: bool = False
    controls: Controls = QUIET

    def check(self) -> None:
        names = self.directions
        bad = [n for n in names if n not in DIRECTIONS]
        if not names or bad or len(set(names)) != len(names):
            raise BadInput(f"expected some of {','.join(DIRECTIONS)}, each once, got {','.join(names) or 'none'}",
                           where="--directions")
        if not (math.isfinite(self.speed_dps) and 0 < self.speed_dps <= MAX_SPEED_DPS):
            raise BadInput(f"expected a joint speed above 0 and at most {MAX_SPEED_DPS:g} deg/s, got "
                           f"{self.speed_dps:g}", where="--speed-dps")
        check_current_limit(self.current_limit_a)
        self.rig.check()


@dataclass(frozen=True)
class RomResult:
    """How the measurement ended, what it found (``assessment``: the directions done, also after a
    stop) and the file written (only when it completed)."""

    request: RomRequest
    outcome: Outcome
    assessment: RomAssessment | None
    path: Path
    model_path: Path
    message: str | None = None

    @property
    def files(self) -> tuple[Path, ...]:
        return written([self.path]) if self.outcome is Outcome.COMPLETED else ()


def rom(req: RomRequest, *, rig: Rig | None = None) -> RomResult:
    """Measure ``req`` (module docstring). Bad input (exit 2) is refused before the rig is opened; a
    stop of the motion is the result's ``outcome`` (nothing written); Ctrl-C propagates."""
    req.check()
    ctl = req.controls
    model_path = standard_input(req.model, "model")
    model = check_physical(PatientModel.load(model_path), str(model_path))
    out = output_path(req.out if req.out is not None else model_path.parent / FILE_NAME, req.force, "--out",
                      kind="rom assessment", inputs=[str(model_path)])
    spec = req.rig
    if spec.simulated and spec.side is None:
        spec = replace(spec, side=model.side)        # the simulated foot is the model's
    outcome, res, message = Outcome.COMPLETED, None, None
    with connected(spec, "rom", ctl.echo, rig) as r:
        try:
            res = assess_rom(r, model, model_name=model_path.name, limits=spec.limits(), cap=req.cap,
                             directions=req.directions, speed_dps=req.speed_dps, current_limit_a=req.current_limit_a,
                             echo=ctl.echo, controls=ctl.stream)
        except RunAborted as exc:
            outcome, message = Outcome.STOPPED, str(exc)
        except OperatorStop as exc:
            outcome, res = Outcome.OPERATOR, exc.partial
            message = "rom assessment stopped by operator; soft stop done, nothing written"
    if outcome is Outcome.COMPLETED:
        write_assessment(assessment_dict(res, model_file=str(model_path), model_hash=model_hash(model),
                                         rig_id=spec.id(), measured_on=today()), out)
    return RomResult(req, outcome, res, out, model_path, message)


def accept_rom(path: str | Path, by: str) -> dict:
    """A clinician (``by``) accepts the assessment at ``path`` as the patient's ROM: the file is
    rewritten with ``accepted``; BadInput when it is not an assessment, already accepted, or ``by``
    is empty. Returns the accepted document."""
    if not by or not by.strip():
        raise BadInput("say who accepts it (recorded in the file)", where="--by")
    doc = read_assessment(path)
    if doc.get("accepted") is not None:
        raise BadInput(f"already accepted by {doc['accepted'].get('by')} on {doc['accepted'].get('on')}",
                       file=str(path), where="field accepted")
    done = accept(doc, by.strip(), today())
    write_assessment(done, Path(path))
    return done
