"""The acquisition stage: a pattern driven on the rig inside the joint-space envelope, recorded as a
session CSV.

:func:`acquire` takes an :class:`AcquireRequest` and returns an :class:`AcquireResult` (the session,
its file, how the motion ended). The envelope is always one unless the request says no patient is
on the rig: the population's (the ROM of every plausible pair of axes), or with a model the
patients its estimate allows. The whole route is checked against it before anything moves, and a
pattern the session drives must be a design shown safe (:func:`check_drivable`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ankle_ocp.app.cliutil import output_path
from ankle_ocp.app.pipeline.common import (QUIET, Controls, Outcome, RigSpec, check_current_limit, connected,
                                          consistency_for)
from ankle_ocp.app.pipeline.designs import DESIGNED_BY, SAFE_COVERAGE
from ankle_ocp.envelope import Envelope, ModelEnvelope, PopulationEnvelope
from ankle_ocp.errors import BadInput, SolverFailure
from ankle_ocp.formats.pattern import parse_pattern, read_pattern
from ankle_ocp.formats.session import Session, read_session
from ankle_ocp.model import PatientModel, check_physical
from ankle_ocp.rom import Rom
from hil.acquire import DEFAULT_APPROACH, DEFAULT_SETTLE_MS, acquire as acquire_stop_and_go, check_pattern
from hil.base import Rig
from hil.continuous import acquire_continuous, fill_sweep
from hil.executor import RunAborted
from hil.stream import OperatorStop, rig_clock
from identification.design_options import PATH_ROM_TOL_DEG
from identification.path_safety import tour_path
from identification.sequential import SD_INFLATION, estimate_population, prior_from_model

ACQUIRE_HINT = ("; a pattern designed for this ROM keeps every plausible patient inside it (ankle-ocp session, or "
                "ankle-ocp design --rom DF,PF,INV,EV), or give the ROM measured on this patient (--rom) or a model of "
                "this patient (--model)")
NO_ENVELOPE_NOTE = ("--no-envelope: no joint-space envelope guards this motion (only the rig range and the firmware's "
                    "limits); never use it with a patient's foot in the rig")


class PathUnsafe(SolverFailure):
    """A designed pattern not driven: its header does not show its path inside the ROM (exit 3)."""


@dataclass(frozen=True)
class AcquireRequest:
    """What to acquire: ``pattern`` (paper, grid:AMP:N, a PATTERN.csv, or the poses (n, 2) in
    degrees) on ``rig`` (its ``side`` is the foot in the rig, default right) into ``out`` (None: not
    written). The envelope: ``model`` (MODEL.json of this patient) or the population's, for ``rom``
    (None: the project's default ROM); ``envelope=False`` only with no patient on the rig.
    ``designed_only``: drive only a pattern whose header shows it designed safe (``session``)."""

    rig: RigSpec
    out: str | Path | None = None
    pattern: str | np.ndarray = "paper"
    rom: Rom | None = None
    model: str | None = None
    envelope: bool = True
    continuous: bool = False
    duration_s: float | None = None           #: continuous: sweep back and forth for this long
    settle_ms: float | None = None            #: stop-and-go (default 150 ms)
    approach: str | None = None               #: stop-and-go: outward (default) | direct
    current_limit_a: float | None = None      #: each motor's current limit (None: the host's default)
    designed_only: bool = False
    force: bool = False
    comments: tuple[str, ...] = ()
    controls: Controls = QUIET

    @property
    def pattern_name(self) -> str:
        return self.pattern if isinstance(self.pattern, str) else "poses"

    def check(self) -> None:
        if self.continuous:
            for opt, given in (("--settle-ms", self.settle_ms is not None), ("--approach", self.approach is not None)):
                if given:
                    raise BadInput(f"{opt} applies to stop-and-go only, not to --continuous", where=opt)
        elif self.duration_s is not None:
            raise BadInput("applies to --continuous only (a stop-and-go pattern for a time budget: "
                           "ankle-ocp design --duration-s)", where="--duration-s")
        for opt, v in (("--duration-s", self.duration_s), ("--settle-ms", self.settle_ms)):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise BadInput(f"expected a positive number, got {v:g}", where=opt)
        if self.approach not in (None, "outward", "direct"):
            raise BadInput(f"expected outward or direct, got {self.approach!r}", where="--approach")
        if not self.envelope and (self.rom is not None or self.model is not None):
            raise BadInput("--no-envelope is for a rig with no patient; it cannot be combined with --rom or --model",
                           where="--no-envelope")
        check_current_limit(self.current_limit_a)
        self.rig.check()


@dataclass(frozen=True)
class AcquireResult:
    """How the acquisition ended (``outcome``; ``stop_reason`` and the one-line ``message`` when it
    stopped), the session recorded (the samples so far after a stop) and its file."""

    request: AcquireRequest
    outcome: Outcome
    session: Session | None
    path: Path | None
    n_poses: int
    envelope: str                         #: the envelope that guarded it ('' for none)
    duration_s: float                     #: on the rig's clock, from the start of the motion to its end
    stop_reason: str | None = None
    message: str | None = None

    @property
    def n_samples(self) -> int:
        return 0 if self.session is None else self.session.n

    @property
    def files(self) -> tuple[Path, ...]:
        return (self.path,) if self.path is not None and self.path.exists() else ()


def check_drivable(pattern: str | Path) -> None:
    """Refuse (:class:`PathUnsafe`, exit 3) to drive a pattern whose header fields do not say that
    its path stays in the ROM and that it is safe for 99.9 % of the population it was designed for:
    ``design`` only warns about the first, and in a session no one reads the warning before the rig
    moves. A pattern without the fields (hand-written, an older design) is refused too."""
    h = read_pattern(pattern).header
    if h.designed_by != DESIGNED_BY or h.path_rom_excess_deg is None:
        raise PathUnsafe(f"{pattern}: its header does not give the path's excess beyond the ROM (no "
                         "'path_rom_excess_deg:' field: not a pattern of this version of 'ankle-ocp design'?); not "
                         "driven: design it again")
    excess = h.path_rom_excess_deg
    if not excess <= PATH_ROM_TOL_DEG:
        raise PathUnsafe(f"{pattern}: the path between its poses leaves the ROM by {excess:.2f} deg for a patient "
                         f"the design's prior allows (at most {PATH_ROM_TOL_DEG:g} deg); not driven: design it "
                         "again with a --rom inside the patient's range or a longer first stage")
    if not (h.established and h.safe_coverage is not None and h.safe_coverage >= SAFE_COVERAGE):
        raise PathUnsafe(f"{pattern}: its header does not show the path safe for {100 * SAFE_COVERAGE:g} % of the "
                         f"patients it may meet (population_safety: {h.population_safety or 'missing'}); not driven")


def check_envelope(envelope: Envelope, psi, theta, t, source: str, what: str = "t", hint: str = "") -> None:
    """Refuse (BadInput, one line, nothing moved) a path whose setpoints leave the envelope: the
    same check the streaming loop makes, once, on every sample up front."""
    ex = envelope.setpoints(psi, theta)
    if ex.breached:
        raise BadInput(ex.line(f"at {what} = {t[ex.index]:.2f} s") + "; nothing was moved" + hint, file=source)


def model_for(req: AcquireRequest) -> PatientModel | None:
    """The request's model (None without one), loaded and checked physical, of the foot in the rig."""
    if req.model is None:
        return None
    model = check_physical(PatientModel.load(req.model), req.model, exercise=False)
    side = req.rig.side or "right"
    if model.side != side:
        raise BadInput(f"the model is of a {model.side} foot, --side is {side}", file=req.model)
    return model


def envelope_for(req: AcquireRequest, model: PatientModel | None) -> Envelope | None:
    """The acquisition's envelope: none only when the request says no patient is on the rig; with
    ``model`` (the request's) the patients its estimate allows (as the second design stage: each of
    them inside the ROM), about its axes if it has no covariance; else the population's."""
    if not req.envelope:
        return None
    rom = req.rom if req.rom is not None else Rom()
    side = req.rig.side or "right"
    if model is None:
        return PopulationEnvelope(rom, side)
    if model.extra.get("covariance_axes_deg2") is None:     # cones only: the ROM about its axes, cones as margin
        return ModelEnvelope(model, rom)
    # the patients the model's estimate allows: the points the second design keeps inside the ROM
    allowed = estimate_population(prior_from_model(model))
    return PopulationEnvelope(rom, side, mean_deg=allowed.mean_deg, sd_deg=allowed.sd_deg,
                              prior=f"the estimate of {Path(req.model).name} times the anatomy prior (the estimate's "
                                    f"sd x{SD_INFLATION:g}: the patients 'design --model' keeps inside the ROM)")


def acquire(req: AcquireRequest, *, rig: Rig | None = None) -> AcquireResult:
    """Acquire ``req`` (see the module docstring); ``rig``: a rig the caller made instead of the
    request's. Bad input (BadInput, exit 2) and an unsafe design (PathUnsafe, exit 3) are refused
    before the rig is opened; a stop of the motion is the result's ``outcome``; Ctrl-C propagates."""
    req.check()
    ctl = req.controls
    limits = req.rig.limits()
    if isinstance(req.pattern, str):
        if req.designed_only:
            check_drivable(req.pattern)
        poses = parse_pattern(req.pattern)
    else:
        poses = np.asarray(req.pattern, float)
    pattern = check_pattern(poses, limits)
    route_poses = pattern
    if req.continuous and req.duration_s is not None:
        route_poses = fill_sweep(pattern, limits, req.duration_s)   # a budget too short: refused before anything moves
    model = model_for(req)
    envelope = envelope_for(req, model)
    consistency = consistency_for(model, req.model)      # the foot moves as the model predicts, or a stop
    if envelope is None:
        ctl.say(NO_ENVELOPE_NOTE)
    else:    # the route acquire streams (via the pre-poses when outward), every control period
        route = "outward" if not req.continuous and (req.approach or DEFAULT_APPROACH) == "outward" else "sweep"
        path = tour_path(route_poses, limits, every=1, approach=route)
        t = np.arange(len(path)) * limits.dt
        check_envelope(envelope, path[:, 0], path[:, 1], t, f"--pattern {req.pattern_name}",
                       f"t (the {'route via the pre-poses' if route == 'outward' else 'path through the poses'})",
                       hint=ACQUIRE_HINT)
    out = None
    if req.out is not None:
        out = output_path(req.out, req.force, default_name="session.csv", kind="session",
                          inputs=[req.pattern] if isinstance(req.pattern, str) and req.pattern.lower().endswith(".csv")
                          else [])
    comments = [c for c in (req.rig.sim_comment(),) if c] + list(req.comments)
    session, outcome, reason, message = None, Outcome.COMPLETED, None, None
    described = envelope.describe() if envelope is not None else ""
    with connected(req.rig, "acquire", ctl.echo, rig) as guard_rig:
        clock = rig_clock(guard_rig)
        t0 = clock.now()
        try:
            if req.continuous:
                session = acquire_continuous(guard_rig, pattern, out, limits=limits, duration_s=req.duration_s,
                                             zero=False, envelope=envelope, consistency=consistency,
                                             current_limit_a=req.current_limit_a,
                                             rig_id=req.rig.rig_id, comments=comments,
                                             pattern_name=req.pattern_name, progress=ctl.progress, echo=ctl.echo,
                                             controls=ctl.stream)
            else:
                session = acquire_stop_and_go(
                    guard_rig, pattern, out, limits=limits, settle_ms=req.settle_ms or DEFAULT_SETTLE_MS, zero=False,
                    rig_id=req.rig.rig_id, comments=comments, pattern_name=req.pattern_name,
                    approach=req.approach or DEFAULT_APPROACH, envelope=envelope, consistency=consistency,
                    current_limit_a=req.current_limit_a, progress=ctl.progress,
                    echo=ctl.echo, controls=ctl.stream)
        except RunAborted as exc:
            outcome, message, reason = Outcome.STOPPED, str(exc), exc.reason
        except OperatorStop as exc:
            outcome, reason = Outcome.OPERATOR, str(exc)
            session = exc.partial if isinstance(exc.partial, Session) else None
            message = f"acquisition stopped: {reason}; soft stop done, motors disabled" + \
                (f"; the samples so far are in {out}" if out is not None else "")
        duration = clock.now() - t0
    if session is None and out is not None and out.exists():    # stopped: the rows so far, from its file
        try:
            session = read_session(out)
        except BadInput:                                         # stopped before its first sample
            session = None
    return AcquireResult(req, outcome, session, out, len(pattern), described, duration, reason, message)
