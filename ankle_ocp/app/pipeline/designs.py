"""The design stage: the acquisition poses that identify the axes best, written as PATTERN.csv.

:func:`design` takes a :class:`DesignRequest` (its defaults are ``ankle-ocp design``'s: the
two-stage workflow's 15 s population-safe first stage of a 60 s budget, the ROM kept for every
prior point and the population rule, acquire's outward rest model) and returns a
:class:`DesignResult`: the design, the pattern's :class:`~ankle_ocp.formats.pattern.PatternHeader`
(what it was designed for and its safety results, as fields) and the figures a front end shows.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ankle_ocp.app.cliutil import output_path
from ankle_ocp.app.pipeline.common import QUIET, Controls
from ankle_ocp.app.session_folder import standard_input
from ankle_ocp.encoders import EDGE_SPREAD_START_COUNTS, EncoderModel
from ankle_ocp.errors import BadInput, SolverFailure
from ankle_ocp.formats.pattern import ESTABLISHED, NO_RULE, NOT_ESTABLISHED, PatternHeader, paper_pattern, \
    write_pattern_csv
from ankle_ocp.formats.session import CONTINUOUS, read_session
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import DEFAULT_ROM, Rom
from identification.design import Design, SafetyResult, design as design_poses
from identification.design_options import MIN_SPACING_DEG, PATH_ROM_TOL_DEG
from identification.fisher import DEFAULT_PRIOR, crb
from identification.path_safety import PopulationSafety, population_rom_excess, rom_excess_deg
from identification.sequential import estimate_population, prior_from_model, redesign_for_prior
from identification.stages import NextStage, StagePolicy, StopReason, next_stage, sweep_time
from identification.tour import SETTLE_S

#: smallest ROM (each direction) an excitation design can work in: at 3 deg the poses leave the
#: axes undetermined (the predicted variance is not even positive), at 5 deg the design succeeds
MIN_DESIGN_ROM_DEG = 5.0
#: the fraction of its population a pattern must be shown safe for before ``session`` drives it
SAFE_COVERAGE = PopulationSafety.coverage
DESIGNED_BY = "ankle-ocp design"


@dataclass(frozen=True)
class DesignRequest:
    """What to design (the defaults are ``ankle-ocp design``'s). ``model``/``session``: the model
    identified from a first session and that session (a second, sequential stage for the rest of
    ``duration_s``); ``one_shot``: one pattern for the whole budget; ``out``: PATTERN.csv (a folder:
    its pattern.csv; None: not written)."""

    out: str | Path | None = None
    rom: Rom = DEFAULT_ROM
    rig_config: str | None = None
    duration_s: float = 60.0
    first_s: float = 15.0
    one_shot: bool = False
    settle_s: float = SETTLE_S
    min_spacing_deg: float = MIN_SPACING_DEG
    prior: str = "population"                 #: population | nominal (the bound over the prior, or its mean)
    model: str | None = None
    session: str | None = None
    start_from: str = "neutral"               #: with a session: neutral | last
    side: str | None = None                   #: None: the model's side, else right
    rom_on: str = "all"                       #: all (and the population rule) | nominal
    rest_model: str | None = None             #: edge-outward | uniform; None: the session's, else edge-outward
    rest_spread_counts: float = EDGE_SPREAD_START_COUNTS
    noise_deg: float = 0.0
    backlash_deg: float = 0.0
    refine: bool = True
    force: bool = False
    controls: Controls = QUIET

    def check(self) -> None:
        """Refuse (BadInput naming the option) what cannot be designed, before anything is written."""
        rom = self.rom
        small = [(n, v) for n, v in zip(("DF", "PF", "INV", "EV"), (rom.df, rom.pf, rom.inv, rom.ev))
                 if v < MIN_DESIGN_ROM_DEG]
        if small:
            raise BadInput(f"{small[0][0]} = {small[0][1]:g} deg: poses inside so small a ROM cannot determine the "
                           f"axes (at least {MIN_DESIGN_ROM_DEG:g} deg each)", where="--rom")
        for name, v in (("--duration-s", self.duration_s), ("--first-s", self.first_s)):
            if not (math.isfinite(v) and v > 0):
                raise BadInput(f"expected a positive duration in seconds, got {v:g}", where=name)
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise BadInput(f"expected a settle time >= 0 s, got {self.settle_s:g}", where="--settle-s")
        if not (math.isfinite(self.min_spacing_deg) and self.min_spacing_deg >= 0):
            raise BadInput(f"expected a spacing >= 0 deg, got {self.min_spacing_deg:g}", where="--min-spacing-deg")
        for name, v in (("--noise-deg", self.noise_deg), ("--backlash-deg", self.backlash_deg)):
            if not (math.isfinite(v) and v >= 0):
                raise BadInput(f"expected a number >= 0, got {v:g}", where=name)
        if self.session and not self.model:
            raise BadInput("--session needs --model (the model identified from that session)", where="--session")
        s = self.rest_spread_counts
        if not (math.isfinite(s) and 0 < s <= 0.5):
            raise BadInput(f"expected a spread in (0, 0.5] counts, got {s:g}", where="--rest-spread-counts")
        for name, v, choices in (("--prior", self.prior, ("population", "nominal")),
                                 ("--rom-on", self.rom_on, ("all", "nominal")),
                                 ("--start-from", self.start_from, ("neutral", "last")),
                                 ("--side", self.side, (None, "right", "left")),
                                 ("--rest-model", self.rest_model, (None, "edge-outward", "uniform"))):
            if v not in choices:
                raise BadInput(f"expected one of {', '.join(c for c in choices if c)}, got {v!r}", where=name)

    @property
    def stage(self) -> str:
        if self.model is not None:
            return "sequential (stage 2)"
        if self.one_shot or self.first_s >= self.duration_s:
            return "one-shot"
        return "two-stage, stage 1 of 2"

    @property
    def budget_s(self) -> float:
        return self.first_s if self.stage.startswith("two-stage") else self.duration_s


@dataclass(frozen=True)
class DesignResult:
    """The designed pattern: where it was written, the design itself, its header fields, and the
    figures and sentences a front end shows (the same sentences are in the pattern's header)."""

    request: DesignRequest
    path: Path | None
    design: Design
    header: PatternHeader
    side: str
    model: str | None                         #: the model of a second stage (its file)
    n_done: int                               #: poses of the first session whose information was included
    criterion: str                            #: every pose inside the ROM for ... (words)
    path_who: str                             #: the prior mean / every prior point
    population_line: str                      #: the ROM check over a population drawn from whom the design was for
    safety_line: str                          #: the population rule's figures ('' without the rule)
    rest_line: str                            #: the measurement model the bound assumes
    paper_sd_deg: dict | None                 #: the published pattern's bound for the prior mean (None: unreachable)
    warnings: tuple[str, ...] = ()
    files: tuple[Path, ...] = field(default=())

    @property
    def stage(self) -> str:
        return self.request.stage

    @property
    def budget_s(self) -> float:
        return self.request.budget_s


def _degs(values) -> str:
    return ",".join(f"{v:.2f}" for v in values)


def safety_line(info: SafetyResult | None) -> str:
    """The population-safety figures in one line ('' without the rule)."""
    if info is None or info.check is None:
        return ""
    c = info.check
    return (f"population safety along the path (sweep and stop-and-go route, {c['path_points']} points): "
            f"{c['n']} fresh patients drawn from {info.population} "
            f"(the design used {info.design_patients} others, "
            f"seed {info.seed}): {100 * c['inside']:.2f} % inside the ROM and reaching every point "
            f"({c['beyond']} beyond, {c['unreachable']} cannot follow; worst excursion {c['worst_deg']:.2f} deg); "
            f"unsafe fraction at most {100 * c['upper_bound']:.3f} % ({100 * c['confidence']:g} % Clopper-Pearson "
            f"upper bound): {100 * info.coverage:g} % safe "
            + ("established" if info.established else "NOT established")
            + f"; that population: mean (tz,ty,pz,py) = {_degs(info.prior_mean_deg)} "
              f"sd = {_degs(info.prior_sd_deg)}")


def pattern_header(d: Design, *, stage: str, side: str, rom: Rom, budget_s: float, settle_s: float,
                   min_spacing_deg: float, rom_on: str, rest: str, nominal_excess_deg: float,
                   poses_deg: np.ndarray | None = None, total_s: float | None = None,
                   predicted_sd_deg: dict | None = None) -> PatternHeader:
    """The header fields of a pattern of design ``d`` (``poses_deg``/``total_s``/``predicted_sd_deg``:
    what is driven and its bound, when not the design's stop-and-go poses: a sweep's passes)."""
    sd = d.expected_sd_deg if predicted_sd_deg is None else predicted_sd_deg
    rule = d.info.population_safety
    return PatternHeader(
        designed_by=DESIGNED_BY, stage=stage, side=side, rom=rom, budget_s=float(budget_s), settle_s=settle_s,
        min_spacing_deg=min_spacing_deg, rom_on=rom_on, nominal_excess_deg=float(nominal_excess_deg),
        path_rom_excess_deg=float(d.info.path_rom_excess_deg), rom_margin_deg=float(d.info.rom_margin_deg),
        population_safety=NO_RULE if rule is None else ESTABLISHED if rule.established else NOT_ESTABLISHED,
        safe_coverage=None if rule is None else float(rule.coverage),
        unsafe_upper_bound=None if rule is None or rule.check is None else float(rule.check["upper_bound"]),
        safe_population=None if rule is None else rule.population, rest_model=rest,
        predicted_sd_deg=(float(sd["ttj"]), float(sd["stj"])),
        n_poses=len(d.poses_deg if poses_deg is None else poses_deg),
        total_s=float(d.total_s if total_s is None else total_s))


def design(req: DesignRequest) -> DesignResult:
    """Design the pattern of ``req`` and write it (see the module docstring). Raises BadInput (exit
    2) for a request that cannot be designed, SolverFailure (exit 3) when no pattern meets the rule."""
    req.check()
    ctl = req.controls
    rom, limits = req.rom, RigLimits.load(req.rig_config)
    model_path = str(standard_input(req.model, "model")) if req.model else None    # a session folder: its model.json
    session_path = str(standard_input(req.session, "session")) if req.session else None
    prior, kind = DEFAULT_PRIOR, ("cubature+mean" if req.prior == "population" else "mean")
    model = done = s1 = None
    if model_path:
        model = PatientModel.load(model_path)
        prior = prior_from_model(model)
    side = req.side or (model.side if model is not None else "right")
    if model is not None and side != model.side:
        ctl.warning(f"warning: {model_path} was identified for the {model.side} foot, designing for the {side} foot")
    if session_path:
        s1 = read_session(session_path)
        done = np.column_stack([s1.psi_deg, s1.theta_deg])
    rest = req.rest_model or (EncoderModel.for_session(s1.comments).rest if s1 is not None else "edge-outward")
    spread = req.rest_spread_counts
    enc = EncoderModel.paper(noise_deg=req.noise_deg, backlash_deg=req.backlash_deg, rest=rest,
                             **({"edge_coast_sd_counts": spread} if rest == "edge-outward" else {}))
    rest_line = ("measurement model: rest_model=edge-outward (acquire --approach outward): gimbal reading off by "
                 f"s*delta_g (delta_g unknown per gimbal, marginalised) + spread {spread:.3g} counts; platform "
                 "step/sqrt(12)" if rest == "edge-outward" else
                 "measurement model: rest_model=uniform: every reading uniform within its count (step/sqrt(12))")
    out = output_path(req.out, req.force, default_name="pattern.csv", kind="pattern") if req.out is not None else None
    kw = dict(encoders=enc, prior_kind=kind, settle_s=req.settle_s, min_spacing_deg=req.min_spacing_deg,
              refine=req.refine, rom_on=req.rom_on, progress=ctl.step)
    stage, budget = req.stage, req.budget_s
    # the pattern must be safe along its path for 99.9 % of the patients it may meet, whatever the
    # prior the bound is averaged over: before any model exists anyone the population prior allows,
    # after it anyone the estimate allows (the design refuses, exit 3, when that is not shown)
    if model is not None:
        start = (0.0, 0.0) if req.start_from == "neutral" else None
        d = redesign_for_prior(prior, done if done is not None else np.empty((0, 2)), budget, rom, limits,
                               side=side, start_deg=start, safe=req.rom_on == "all", **kw)
    else:
        d = design_poses(rom, limits, budget, prior=prior, side=side,
                         safety=PopulationSafety() if req.rom_on == "all" else None, **kw)
    # the poses over the population the design was made safe for (with a model: the patients the
    # estimate allows, see estimate_population; its prior alone holds some no pattern can move)
    population, who = (estimate_population(prior), "the patients the estimate allows") if model is not None \
        else (prior, "the prior")
    if ctl.step is not None:
        ctl.step(f"checking the ROM over a population drawn from {who}")
    pop = population_rom_excess(d.poses_deg, rom, population, side=side)
    rule = d.info.population_safety
    # with the rule the second stage is designed for the patients the estimate allows (redesign_for_prior)
    designed_for, prior_name = prior, ("model " + model_path if model_path else req.prior)
    if model is not None and req.rom_on == "all":
        designed_for = estimate_population(prior)
        prior_name = f"the patients model {model_path} allows (its prior x the anatomy prior)"
    try:                                # the published pattern, for comparison: some feet cannot follow it
        paper = crb(prior.mean_deg, paper_pattern(), enc)
        paper_sd = {"ttj": paper.ttj_sd_deg, "stj": paper.stj_sd_deg}
    except SolverFailure:
        paper_sd = None
    crit = ("inside the ROM for the prior mean and each mean +-2 sd point" if req.rom_on == "all"
            else "inside the ROM for the prior mean only")
    nom_excess = rom_excess_deg(prior.mean_deg, d.poses_deg, rom, side)
    # design() keeps the jerk-limited path between the poses (the sweep of acquire --continuous and
    # the stop-and-go route via the pre-poses) inside the ROM too, pulling the poses in when it bulges out
    path_excess, pulled_in = d.info.path_rom_excess_deg, d.info.rom_margin_deg
    path_who = "every prior point" if req.rom_on == "all" else "the prior mean"
    pop_line = (f"ROM check over {pop['n']} patients drawn from {who}: {100 * pop['inside']:.1f} % stay inside, "
                f"95th percentile excess {pop['p95_deg']:.1f} deg, {100 * pop['unreachable']:.1f} % cannot reach "
                f"every pose")
    s_line = safety_line(rule)
    header = pattern_header(d, stage=stage, side=side, rom=rom, budget_s=budget, settle_s=req.settle_s,
                            min_spacing_deg=req.min_spacing_deg, rom_on=req.rom_on, rest=rest,
                            nominal_excess_deg=nom_excess)
    comments = [
        f"ankle-ocp design: A-optimal stop-and-go identification pattern ({stage}); side {side}",
        f"rom_deg DF,PF,INV,EV = {rom.df:g},{rom.pf:g},{rom.inv:g},{rom.ev:g}; duration budget {budget:g} s; "
        f"settle {req.settle_s:g} s; min spacing {req.min_spacing_deg:g} deg",
        f"safety criterion: every pose {crit} (rom_on={req.rom_on}); nominal excess {nom_excess:.2f} deg at the "
        f"poses; along the path between them {path_excess:.2f} deg for {path_who} (poses pulled "
        f"{pulled_in:.2f} deg inside the ROM for it)",
        rest_line,
        pop_line,
        *([s_line] if s_line else []),
        f"prior: {prior_name} mean (tz,ty,pz,py) = {_degs(designed_for.mean_deg)} sd = {_degs(designed_for.sd_deg)}",
    ]
    if session_path:
        comments.append(f"first session {session_path}: {len(done)} poses, their information included")
    comments += [
        f"predicted bound (prior RMS): TTJ {d.expected_sd_deg['ttj']:.3f} deg, STJ {d.expected_sd_deg['stj']:.3f} deg; "
        f"nominal axes: TTJ {d.nominal_sd_deg['ttj']:.3f}, STJ {d.nominal_sd_deg['stj']:.3f} deg",
        f"{len(d.poses_deg)} poses, planned total {d.total_s:.2f} s (incl. return to neutral); t_s = planned arrival",
    ]
    if out is not None:
        write_pattern_csv(out, d.poses_deg, d.arrival_s, comments, header)
    warnings = []
    if path_excess > PATH_ROM_TOL_DEG:
        warnings.append(f"the path between the poses still leaves the ROM by {path_excess:.2f} deg after "
                        f"{len(d.info.path_attempts)} designs; give a --rom that much inside the patient's range")
    if model is not None and done is None:
        warnings.append("no --session given: the information already collected is not added to this design "
                        "(give the first SESSION.csv with --session)")
    return DesignResult(req, out, d, header, side, model_path, 0 if done is None else len(done), crit, path_who,
                        pop_line, s_line, rest_line, paper_sd, tuple(warnings), (out,) if out is not None else ())


@dataclass(frozen=True)
class NextStageRequest:
    """A later stage of a staged session (``pipeline.sessions.Staged``): designed by
    :func:`identification.stages.next_stage` for the patients ``model`` allows (the population rule,
    as a second stage's), with the information of the stop-and-go ``sessions`` acquired so far and
    ``remaining_s`` of the budget; its pattern (a sweep's passes when continuous) written to ``out``."""

    out: str | Path
    model: str | Path
    sessions: tuple[str | Path, ...]
    remaining_s: float
    index: int
    rom: Rom = DEFAULT_ROM
    rig_config: str | None = None
    side: str = "right"
    policy: StagePolicy = StagePolicy()
    refine: bool = True
    force: bool = False
    controls: Controls = QUIET


@dataclass(frozen=True)
class NextStageResult:
    """The decision (:class:`identification.stages.NextStage`: stop and why, or the stage's kind,
    poses and predicted bound), the pattern written (None when the session stops) and, when the
    next design was refused by the population rule, why."""

    request: NextStageRequest
    path: Path | None
    next: NextStage
    refused: str | None = None

    @property
    def files(self) -> tuple[Path, ...]:
        return (self.path,) if self.path is not None else ()


def design_next_stage(req: NextStageRequest) -> NextStageResult:
    """Decide and design the next stage of a staged session (see :class:`NextStageRequest`); a design
    the population rule refuses is the result's ``refused`` (the session ends with the model so far)."""
    ctl = req.controls
    model = PatientModel.load(standard_input(req.model, "model"))
    sessions = [read_session(standard_input(s, "session")) for s in req.sessions]
    done = [np.column_stack([x.psi_deg, x.theta_deg]) for x in sessions if x.header.acquisition != CONTINUOUS]
    rest = EncoderModel.for_session(sessions[0].comments).rest if sessions else "edge-outward"
    enc = EncoderModel.paper(rest=rest, **({"edge_coast_sd_counts": EDGE_SPREAD_START_COUNTS}
                                           if rest == "edge-outward" else {}))
    limits = RigLimits.load(req.rig_config)
    cones = {"ttj": model.ttj_ci95_deg, "stj": model.stj_ci95_deg}
    try:
        nxt = next_stage(prior_from_model(model), cones, np.vstack(done) if done else np.empty((0, 2)),
                         req.remaining_s, req.index, req.rom, limits, enc, side=req.side, policy=req.policy,
                         progress=ctl.step, refine=req.refine)
    except SolverFailure as exc:
        return NextStageResult(req, None, NextStage(req.index, StopReason.REFUSED, cones_deg=cones), str(exc))
    if not nxt.proceed:
        return NextStageResult(req, None, nxt)
    d = nxt.design
    stage = f"staged (stage {req.index}, {nxt.kind.value})"
    header = pattern_header(d, stage=stage, side=req.side, rom=req.rom, budget_s=nxt.budget_s, settle_s=SETTLE_S,
                            min_spacing_deg=MIN_SPACING_DEG, rom_on="all", rest=rest,
                            nominal_excess_deg=rom_excess_deg(prior_from_model(model).mean_deg, d.poses_deg,
                                                              req.rom, req.side),
                            poses_deg=nxt.poses_deg, total_s=sweep_time(nxt.poses_deg, limits),
                            predicted_sd_deg=nxt.predicted_sd_deg)
    sd = nxt.predicted_sd_deg
    comments = [f"ankle-ocp design: stage {req.index} of a staged session ({nxt.kind.value}); side {req.side}",
                f"designed for the patients model {req.model} allows (its 95 % cones TTJ {cones['ttj']:.3f}, "
                f"STJ {cones['stj']:.3f} deg), {len(np.vstack(done)) if done else 0} stop-and-go poses' "
                f"information included; budget {nxt.budget_s:g} s",
                *([s_line] if (s_line := safety_line(d.info.population_safety)) else []),
                f"predicted bound (prior RMS): TTJ {sd['ttj']:.3f} deg, STJ {sd['stj']:.3f} deg"]
    if nxt.sweep_check is not None:
        comments.append(f"the sweep's passes retrace the designed moves ({nxt.sweep_check['moves']} moves backwards, "
                        f"largest deviation {nxt.sweep_check['max_deviation_deg']:.2g} deg)")
    out = output_path(req.out, req.force, default_name="pattern.csv", kind="pattern")
    write_pattern_csv(out, nxt.poses_deg, nxt.arrival_s, comments, header)
    return NextStageResult(req, out, nxt)
