"""The designed acquisition in one step, into one session folder: a loop over stage requests.

:func:`session` runs the stages of a :class:`SessionPlan` one after the other, each the pipeline's
own stage (:func:`~ankle_ocp.app.pipeline.designs.design`, :func:`~ankle_ocp.app.pipeline.acquisitions.
acquire`, :func:`~ankle_ocp.app.pipeline.identifications.identify`) given its request, so its checks are
the same as on its own. The plan is asked for the next stage after each one (a stopping rule may
decide from the results so far). :class:`Staged` (``ankle-ocp session``, the default) keeps going
while it pays: a first pattern safe for 99.9 % of the population prior, its acquisition inside the
population envelope and its model; then each next stage decided and designed by
:func:`identification.stages.next_stage` for the patients the estimate so far allows (the population
rule of a second stage; a sweep only when its passes retrace the designed moves), until both 95 %
cones are within the target or the budget is spent; the result says which
(:class:`~identification.stages.StopReason`). :class:`TwoStage` (``ankle-ocp session --two-stage``)
is the same first stage, one second pattern designed for its model and the poses measured, its
acquisition inside the envelope of the patients the model allows, and the joint fit.

A stage that stops keeps every file written: the result says which stage, why, the exit code of
its cause, and which stage must be redone with other options before the session can continue
(``resume``: each stage whose file is there and whole is reused, a staged session's later decisions
and designs made again from the reused fits, the same inputs giving the same patterns; a cut-off
recording is kept under a new name and acquired again; recorded data is never replaced, ``force``
included).

With a ``patient`` the record decides the foot (the rig's ``side``), the patient id stored in the
models and the ROM the acquisitions are kept inside (the record's current ROM, narrowed by
``rom``), before anything moves; a session that completes is registered as a visit of the
patient (the result's ``recorded``); one that stopped is not (``resume`` completes it, and then it is).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

from ankle_ocp.app.pipeline import acquisitions, designs, identifications
from ankle_ocp.app.pipeline.acquisitions import AcquireRequest, AcquireResult, PathUnsafe
from ankle_ocp.app.pipeline.common import QUIET, Controls, Outcome, RigSpec, check_current_limit
from ankle_ocp.app.pipeline.designs import DesignRequest, NextStageRequest, NextStageResult
from ankle_ocp.app.pipeline.identifications import IdentifyRequest
from ankle_ocp.app.pipeline.records import PatientRef, Recorded, narrower, register, with_record
from ankle_ocp.app.session_folder import FILES, MAX_STAGES, STAGED_FILES, TWO_STAGE_FILES
from ankle_ocp.errors import AnkleOcpError, BadInput
from ankle_ocp.formats.pattern import read_pattern
from ankle_ocp.formats.session import read_session
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import DEFAULT_ROM, Rom
from hil.stream import OperatorStop
from identification.stages import TARGET_CONE_DEG, StageKind, StagePolicy, StopReason


@dataclass(frozen=True)
class SessionRequest:
    """A designed session on ``rig`` (its ``side`` is the foot in the rig) into the folder ``out``:
    ``duration_s`` of acquisition in all, ``first_s`` of it the population-safe first stage, the
    patterns kept inside ``rom``. ``resume`` continues a stopped session in the folder, ``force``
    starts afresh (recorded sessions kept under new names); ``patient``: the record's foot and ROM,
    the session registered (module docstring); ``current_limit_a`` each motor's current limit in both
    acquisitions (None: the host's default)."""

    out: str | Path
    rig: RigSpec
    rom: Rom = DEFAULT_ROM
    duration_s: float = 60.0
    first_s: float = 15.0
    patient_id: str | None = None
    refine: bool = True
    resume: bool = False
    force: bool = False
    staged: bool = True                       #: :class:`Staged` (False: :class:`TwoStage`)
    target_cone_deg: float = TARGET_CONE_DEG  #: staged: stop when both 95 % cones are within this
    controls: Controls = QUIET
    patient: PatientRef | None = None
    current_limit_a: float | None = None      #: each motor's current limit in the acquisitions (None: the host's default)

    @property
    def side(self) -> str:
        return self.rig.side or "right"

    def check(self) -> None:
        for name, v in (("--duration-s", self.duration_s), ("--first-s", self.first_s)):
            if not (math.isfinite(v) and v > 0):
                raise BadInput(f"expected a positive duration in seconds, got {v:g}", where=name)
        if self.first_s >= self.duration_s:
            raise BadInput(f"the first stage ({self.first_s:g} s) must be shorter than the whole --duration-s "
                           f"({self.duration_s:g} s): the second stage gets the rest", where="--first-s")
        if not (math.isfinite(self.target_cone_deg) and self.target_cone_deg > 0):
            raise BadInput(f"expected a positive cone in degrees, got {self.target_cone_deg:g}",
                           where="--target-cone-deg")
        most = 1 + (self.duration_s - self.first_s) / StagePolicy().min_stage_s
        if self.staged and most > MAX_STAGES:   # the folder's file names (which the record keeps) end there
            raise BadInput(f"a staged session of {self.duration_s:g} s may make {math.floor(most)} stages, more than "
                           f"the {MAX_STAGES} it names files for: give a shorter --duration-s", where="--duration-s")
        folder = Path(self.out)
        if folder.exists() and not folder.is_dir():
            raise BadInput("is not a folder (expected the session folder to write)", file=str(folder), where="--out")
        check_current_limit(self.current_limit_a)
        self.rig.check()


@dataclass(frozen=True)
class Stage:
    """One step of a session: its key, its title, the folder file it writes and its request."""

    key: str
    title: str
    output: str                               #: a key of FILES / TWO_STAGE_FILES
    request: DesignRequest | NextStageRequest | AcquireRequest | IdentifyRequest

    @property
    def recorded(self) -> bool:
        """It records data on the rig (never replaced)."""
        return isinstance(self.request, AcquireRequest)


class SessionPlan(Protocol):
    """The stages of a session: :meth:`next_stage` after the results so far (None: done)."""

    total: int | None

    def next_stage(self, done: list["StageResult"]) -> Stage | None: ...


def folder_path(folder: Path, key: str) -> Path:
    """The file of ``key``: a key of FILES / TWO_STAGE_FILES, or a later stage's (``pattern_3``,
    ``session_3``, ``model_2`` ...: its name with .csv, models .json)."""
    known = {**FILES, **TWO_STAGE_FILES}
    if key in known:
        return folder / known[key]
    return folder / (f"{key}.json" if key.startswith("model") else f"{key}.csv")


class TwoStage:
    """The two-stage designed acquisition of ``ankle-ocp session`` (module docstring)."""

    total = 6

    def __init__(self, req: SessionRequest):
        f, p = Path(req.out), lambda key: str(folder_path(Path(req.out), key))
        d = dict(rom=req.rom, rig_config=req.rig.config, side=req.side, refine=req.refine, force=req.force)
        ident = dict(side=req.side, patient_id=req.patient_id, rig_id=req.rig.rig_id, force=req.force)
        # the joint-space envelope of each acquisition: the population's, then the patients the first model allows
        acq = dict(rig=req.rig, rom=req.rom, designed_only=True, current_limit_a=req.current_limit_a)
        self.folder = f
        self.stages = (
            Stage("design1", "first design (population-safe)", "pattern_first",
                  DesignRequest(p("pattern_first"), duration_s=req.duration_s, first_s=req.first_s, **d)),
            Stage("acquire1", "first acquisition", "session_first",
                  AcquireRequest(out=p("session_first"), pattern=p("pattern_first"), **acq)),
            Stage("identify1", "identification of the first session", "model_first",
                  IdentifyRequest((p("session_first"),), p("model_first"), **ident)),
            Stage("design2", "second design (for that model and session)", "pattern_second",
                  DesignRequest(p("pattern_second"), model=p("model_first"), session=p("session_first"),
                                duration_s=req.duration_s - req.first_s, **d)),
            Stage("acquire2", "second acquisition", "session_second",
                  AcquireRequest(out=p("session_second"), pattern=p("pattern_second"), model=p("model_first"), **acq)),
            Stage("identify2", "joint identification of both sessions", "model",
                  IdentifyRequest((p("session_first"), p("session_second")), p("model"), **ident)),
        )

    def next_stage(self, done: list["StageResult"]) -> Stage | None:
        return self.stages[len(done)] if len(done) < len(self.stages) else None

    #: two stages spend the whole budget
    stopped_because = StopReason.BUDGET
    decisions: tuple = ()


class Staged:
    """The session as a loop over stages (module docstring): :class:`TwoStage`'s first three stages,
    then per stage K a decision and design (:class:`~ankle_ocp.app.pipeline.designs.NextStageRequest`),
    its acquisition (continuous for a sweep) inside the envelope of the patients the last model
    allows, and the fit of every session so far; at the stop a joint fit of all into model.json.
    ``stopped_because`` and ``decisions`` (each decision's record) say how it ended."""

    total = None

    def __init__(self, req: SessionRequest, policy: StagePolicy | None = None):
        self.req = req
        self.policy = policy or StagePolicy(target_cone_deg=req.target_cone_deg, first_s=req.first_s)
        self.stages = TwoStage(req).stages[:3]
        self.folder = Path(req.out)
        self.stopped_because: StopReason | None = None
        self.decisions: list[dict] = []
        self.refused: str | None = None
        self._ident = dict(side=req.side, patient_id=req.patient_id, rig_id=req.rig.rig_id, force=req.force)

    def _file(self, kind: str, k: int) -> str:
        """The folder key of stage ``k``'s pattern, session or model (the first two stages' usual names)."""
        if k <= 2 and kind != "model":
            return f"{kind}_{'first' if k == 1 else 'second'}"
        return "model_first" if k == 1 else f"{kind}_{k}"

    def _sessions(self, done: list["StageResult"]) -> tuple[str, ...]:
        return tuple(str(s.path) for s in done if s.stage.recorded)

    def _spent(self, done: list["StageResult"]) -> float:
        nxt = [s.result.next.budget_s for s in done if isinstance(s.result, NextStageResult)]
        return self.req.first_s + float(sum(nxt))

    def next_stage(self, done: list["StageResult"]) -> Stage | None:
        if len(done) < len(self.stages):
            return self.stages[len(done)]
        last, k = done[-1], sum(s.stage.recorded for s in done) + 1
        p = lambda key: str(folder_path(self.folder, key))  # noqa: E731
        if last.stage.key == "identify_final":
            return None
        if isinstance(last.stage.request, IdentifyRequest):
            return Stage(f"design{k}", f"acquisition {k}: decision and design", self._file("pattern", k),
                         NextStageRequest(p(self._file("pattern", k)), str(last.path), self._sessions(done),
                                          self.req.duration_s - self._spent(done), k, rom=self.req.rom,
                                          rig_config=self.req.rig.config, side=self.req.side, policy=self.policy,
                                          refine=self.req.refine, force=self.req.force))
        if isinstance(last.result, NextStageResult):
            nxt = last.result.next
            self.decisions.append({**nxt.record(), **({"refused": last.result.refused} if last.result.refused else {})})
            if not nxt.proceed:
                self.stopped_because, self.refused = nxt.stop, last.result.refused
                return Stage("identify_final", f"joint identification of all {k - 1} acquisitions", "model",
                             IdentifyRequest(self._sessions(done), p("model"), **self._ident))
            model = [s for s in done if isinstance(s.stage.request, IdentifyRequest)][-1].path
            return Stage(f"acquire{k}", f"acquisition {k} ({nxt.kind.value})", self._file("session", k),
                         AcquireRequest(rig=self.req.rig, out=p(self._file("session", k)), pattern=str(last.path),
                                        rom=self.req.rom, model=str(model), designed_only=True,
                                        continuous=nxt.kind is StageKind.CONTINUOUS,
                                        current_limit_a=self.req.current_limit_a))
        # an acquisition: the fit of every session so far
        return Stage(f"identify{k - 1}", f"identification of acquisitions 1-{k - 1}", self._file("model", k - 1),
                     IdentifyRequest(self._sessions(done), p(self._file("model", k - 1)), **self._ident))


@dataclass(frozen=True)
class StageResult:
    """A stage done: its result (None when a file already there was used), and a recording of the
    folder set aside (kept under a new name) before it ran."""

    stage: Stage
    result: Any
    path: Path
    set_aside: Path | None = None

    @property
    def reused(self) -> bool:
        return self.result is None


@dataclass(frozen=True)
class SessionStop:
    """Where and why a session stopped: stage ``index`` (1-based), its cause's ``exit_code`` (2 bad
    input, 3 stopped or refused, 130 Ctrl-C), the files ``kept`` in the folder and, when continuing
    alone would repeat the refusal, the stage to redo with other options (``redo``)."""

    index: int
    stage: Stage
    outcome: Outcome
    reason: str
    exit_code: int
    kept: tuple[str, ...]
    redo: Stage | None = None


@dataclass(frozen=True)
class SessionResult:
    """The session folder, how the session ended, every stage done, and the joint model."""

    request: SessionRequest
    folder: Path
    outcome: Outcome
    stages: tuple[StageResult, ...]
    stop: SessionStop | None = None
    stopped_because: StopReason | None = None    #: a completed session: why it did not go on
    decisions: tuple[dict, ...] = ()             #: a staged session: each next-stage decision's record
    recorded: Recorded | None = None          #: with a patient, a completed session's registration

    @property
    def model_path(self) -> Path:
        return folder_path(self.folder, "model")

    @property
    def model(self) -> PatientModel | None:
        return PatientModel.load(self.model_path) if self.outcome is Outcome.COMPLETED else None

    @property
    def identification(self):
        """The last identification run here (the joint fit when the session completed)."""
        ids = [s.result.identification for s in self.stages
               if s.result is not None and hasattr(s.result, "identification")]
        return ids[-1] if ids else None

    @property
    def acquisitions(self) -> tuple[AcquireResult, ...]:
        return tuple(s.result for s in self.stages if isinstance(s.result, AcquireResult))

    @property
    def files(self) -> tuple[Path, ...]:
        return tuple(s.path for s in self.stages if s.path.exists())


def whole(path: Path) -> bool:
    """A session file that the acquisition closed properly (not stopped, not cut off)."""
    try:
        h = read_session(path).header
    except BadInput:
        return False
    return h.stopped is None and h.complete is not None


def set_aside(path: Path, tag: str) -> Path:
    """Rename a recorded session out of the way (``NAME.TAG-N.csv``), never deleting it."""
    n = 1
    while (aside := path.with_name(f"{path.stem}.{tag}-{n}{path.suffix}")).exists():
        n += 1
    path.rename(aside)
    return aside


def check_resumed(req: SessionRequest, stages: tuple[Stage, ...]) -> None:
    """``resume`` continues the session it finds: refuse (exit 2) when a pattern already in the
    folder was designed for another foot, ROM or time budget than the request says, or its second
    pattern by the other kind of session (staged or two-stage) (its header fields; a pattern without
    them is left to the session's check before it is driven)."""
    second = folder_path(Path(req.out), "pattern_second")
    try:
        made = read_pattern(second).header.stage if second.exists() else None
    except BadInput:
        made = None
    if made is not None and made.startswith("staged") != req.staged:
        raise BadInput(f"was designed by a {'staged' if made.startswith('staged') else 'two-stage'} session: "
                       f"--resume continues it as it was started ({'without' if req.staged else 'with'} "
                       "--two-stage), or --force starts afresh", file=str(second), where="--resume")
    for stage in stages:
        path = folder_path(Path(req.out), stage.output)
        if not isinstance(stage.request, DesignRequest) or not path.exists():
            continue
        try:
            h = read_pattern(path).header
        except BadInput:
            continue                                     # the stage itself reports an unreadable file
        budget = stage.request.budget_s
        found = []
        if h.side is not None and h.side != req.side:
            found.append(f"the {h.side} foot (--side {req.side})")
        if h.rom is not None and h.rom != req.rom:
            found.append(f"ROM {h.rom.text()} (--rom {req.rom.text()})")
        if h.budget_s is not None and not math.isclose(h.budget_s, budget, abs_tol=1e-6):
            found.append(f"a {h.budget_s:g} s budget (this call: {budget:g} s)")
        if found:
            raise BadInput(f"was designed for {' and '.join(found)}: --resume continues the session in the folder "
                           "with the options it was started with; give those, or --force to start afresh",
                           file=str(path), where="--resume")


def _run(request, controls: Controls):
    """One stage's own pipeline function, with the session's controls."""
    request = replace(request, controls=controls)
    if isinstance(request, DesignRequest):
        return designs.design(request)
    if isinstance(request, NextStageRequest):
        return designs.design_next_stage(request)
    if isinstance(request, AcquireRequest):
        return acquisitions.acquire(request)
    return identifications.identify(request)


def session(req: SessionRequest, plan: SessionPlan | None = None) -> SessionResult:
    """Run the stages of ``plan`` (default :class:`TwoStage`) into ``req.out`` (module docstring).
    Bad input is refused before anything is written or moved; a stop of a stage after something
    was written is the result's ``stop``; before that its cause is raised as it is."""
    req.check()
    if req.patient is not None:
        req = for_patient(req)
    plan = plan or (Staged(req) if req.staged else TwoStage(req))
    stages = tuple(getattr(plan, "stages", ()))
    folder, ctl = Path(req.out), req.controls
    paths = [folder_path(folder, s.output) for s in stages]
    if req.staged:          # its later stages' files too (the names it may write)
        paths += [folder_path(folder, k) for k in STAGED_FILES]
        paths += [folder_path(folder, k) for k in ("pattern_second", "session_second", "model")]
        paths = list(dict.fromkeys(paths))
    present = [p.name for p in paths if p.exists()]
    if present and not (req.resume or req.force):
        raise BadInput(f"already holds {', '.join(present)}: --resume continues that session, --force replaces "
                       "its patterns and models (recorded sessions are kept under new names)", file=str(folder),
                       where="--out")
    if req.resume:
        check_resumed(req, stages)
    folder.mkdir(parents=True, exist_ok=True)
    total = f"/{plan.total}" if plan.total else ""
    done: list[StageResult] = []
    while (stage := plan.next_stage(done)) is not None:
        k = len(done) + 1
        out = folder_path(folder, stage.output)
        aside = None
        again = isinstance(stage.request, NextStageRequest)   # a decision: made again from the reused fits
        if out.exists() and req.resume and again:
            stage = replace(stage, request=replace(stage.request, force=True))
        elif out.exists():
            if req.resume and (not stage.recorded or whole(out)):
                ctl.say(f"session: stage {k}{total} {stage.title}: using {out}")
                done.append(StageResult(stage, None, out))
                continue
            if stage.recorded:                          # recorded data is never replaced, even with --force
                aside = set_aside(out, "stopped" if req.resume else "earlier")
                ctl.say(f"session: stage {k}{total} {stage.title}: {out.name} "
                        f"{'was cut off' if req.resume else 'is kept'}; kept as {aside.name}")
        ctl.say(f"session: stage {k}{total} {stage.title} -> {out}")
        written = [p.name for p in paths if p.exists()]
        try:
            ctl.check_stop()
            result = _run(stage.request, ctl)
        except (AnkleOcpError, KeyboardInterrupt) as exc:
            kept = tuple(p.name for p in paths if p.exists())
            if not kept and not written and not isinstance(exc, OperatorStop):
                raise                                   # nothing written yet: the stage's own message and code
            stop = _stopped(k, stage, exc, kept, done)
            return SessionResult(req, folder, stop.outcome, tuple(done), stop)
        done.append(StageResult(stage, result, out, aside))
        if ctl.result is not None:
            ctl.result(result)
        if isinstance(result, AcquireResult) and result.outcome is not Outcome.COMPLETED:
            stop = SessionStop(k, stage, result.outcome, result.message or result.outcome.value, 3,
                               tuple(p.name for p in paths if p.exists()))
            return SessionResult(req, folder, stop.outcome, tuple(done), stop)
    recorded = None
    if req.patient is not None:
        recorded = register(req.patient, "the session", folder,
                            lambda rec: rec.register_session_folder(req.patient.pid, folder))
    return SessionResult(req, folder, Outcome.COMPLETED, tuple(done), stopped_because=plan.stopped_because,
                         decisions=tuple(plan.decisions), recorded=recorded)


def for_patient(req: SessionRequest) -> SessionRequest:
    """``req`` for its patient in the record: the record's foot (another ``side`` refused), its id in
    the models (another ``patient_id`` refused), the acquisitions inside the record's current ROM
    (narrowed by ``req.rom``; without a ROM in the record, ``req.rom``)."""
    pid = req.patient.pid
    info = with_record(req.patient, lambda rec: rec.patient(pid))
    if req.rig.side is not None and req.rig.side != info.side:
        raise BadInput(f"patient {pid} is recorded with the {info.side} foot, not the {req.rig.side} one: nothing was "
                       "moved", where="--side")
    if req.patient_id is not None and req.patient_id != pid:
        raise BadInput(f"is {req.patient_id!r}, but the session is for patient {pid} (--patient): give one of them",
                       where="--patient-id")
    rom = req.rom if info.rom is None else narrower(info.rom, req.rom)
    ctl = req.controls
    if info.rom is None:
        ctl.warning(f"warning: patient {pid} has no ROM in the record: the acquisitions are kept inside ROM "
                    f"{rom.text()} deg (DF,PF,INV,EV); 'ankle-ocp patient rom {pid} DF,PF,INV,EV' enters it")
    else:
        ctl.say(f"session: patient {pid}, {info.side} foot: acquisitions inside ROM {rom.text()} deg (DF,PF,INV,EV), "
                "the record's" + ("" if rom == info.rom else " narrowed by --rom"))
    return replace(req, rig=replace(req.rig, side=info.side), rom=rom, patient_id=pid)


def _stopped(k: int, stage: Stage, exc: BaseException, kept: tuple[str, ...], done: list[StageResult]) -> SessionStop:
    """What a stage's exception means for the session: its code, and the stage to redo (a refused
    fit or design, or a pattern not driven: continuing alone would refuse it again)."""
    if isinstance(exc, OperatorStop):
        outcome, code = Outcome.OPERATOR, 3
    elif isinstance(exc, KeyboardInterrupt):
        outcome, code = Outcome.INTERRUPTED, getattr(exc, "exit_code", 130)
    else:
        outcome, code = Outcome.REFUSED, exc.exit_code
    redo = None
    if isinstance(exc, PathUnsafe) and done:
        redo = done[-1].stage                    # the design of the pattern not driven
    elif code == 3 and not stage.recorded and outcome is Outcome.REFUSED:
        redo = stage
    return SessionStop(k, stage, outcome, str(exc) or "interrupted (motors stopped)", code, kept, redo)
