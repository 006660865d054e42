"""``ankle-ocp design``: choose the acquisition poses that identify the axes best (PATTERN.csv)."""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from ankle_ocp.app.cliutil import Progress, output_path
from ankle_ocp.app.session_folder import standard_input
from ankle_ocp.encoders import EDGE_SPREAD_START_COUNTS, EncoderModel
from ankle_ocp.errors import BadInput, SolverFailure
from ankle_ocp.formats.pattern import paper_pattern, write_pattern_csv
from ankle_ocp.formats.session import read_session
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import DEFAULT_ROM, Rom

#: smallest ROM (each direction) an excitation design can work in: at 3 deg the poses leave the
#: axes undetermined (the predicted variance is not even positive), at 5 deg the design succeeds
MIN_DESIGN_ROM_DEG = 5.0
from identification.design import design
from identification.design_options import MIN_SPACING_DEG, PATH_ROM_TOL_DEG
from identification.path_safety import PopulationSafety, population_rom_excess, rom_excess_deg
from identification.tour import SETTLE_S
from identification.fisher import DEFAULT_PRIOR, crb
from identification.sequential import estimate_population, prior_from_model, redesign_for_prior


def _float(text: str) -> float:
    """Any number (range checks are done in :func:`run`, so the message can name the field)."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("design", help="optimise the identification poses (A-optimal, over a prior of patients)",
                       description="Choose and order the gimbal poses of a stop-and-go identification run that "
                                   "minimise the expected Cramer-Rao bound of the two axis directions over a prior "
                                   "population of axes (Isman & Inman 1969, Inman 1976), inside the patient's ROM "
                                   "and the rig's range, fitting the time budget with jerk-limited moves.")
    p.add_argument("--rom", default=DEFAULT_ROM.text(),
                   help=f"patient range of motion DF,PF,INV,EV in degrees (default {DEFAULT_ROM.text()})")
    p.add_argument("--rig", default=None, help="RIG.toml with the gimbal limits (default: built-in limits)")
    p.add_argument("--duration-s", type=_float, default=60.0, help="acquisition time budget in s (default 60)")
    p.add_argument("--settle-s", type=_float, default=None, help="settle time at each pose in s (default 0.3)")
    p.add_argument("--min-spacing-deg", type=_float, default=None,
                   help="minimum distance between two poses in deg (default 1.5)")
    p.add_argument("--prior", choices=("population", "nominal"), default="population",
                   help="population: expected bound over the anatomical prior (default); nominal: its mean only")
    p.add_argument("--first-s", type=_float, default=15.0,
                   help="two-stage workflow (default): length in s of the first, population-safe pattern; "
                        "the rest of --duration-s is designed afterwards with --model/--session (default 15)")
    p.add_argument("--one-shot", action="store_true",
                   help="one pattern for the whole --duration-s from the population prior (no second stage)")
    p.add_argument("--model", default=None,
                   help="MODEL.json (or a session folder) identified from the first session: design the remaining --duration-s for "
                        "that estimate and its uncertainty (sequential design, stage 2)")
    p.add_argument("--session", default=None,
                   help="with --model: the first SESSION.csv (or its session folder); its poses' Fisher information is added, so the new "
                        "poses complement those already measured")
    p.add_argument("--start-from", choices=("neutral", "last"), default="neutral",
                   help="with --session: where the second tour starts; acquire returns to neutral after a "
                        "session (default), 'last' = the first session's last pose")
    p.add_argument("--side", choices=("right", "left"), default=None,
                   help="which foot is in the rig (default: the model's side, else right); a left foot's "
                        "pattern is the mirrored design")
    p.add_argument("--rom-on", choices=("all", "nominal"), default="all",
                   help="safety criterion: all = the poses stay inside the ROM for the prior's mean and for each "
                        "of its mean +-2 sd points (default), and the population rule: poses and path inside the ROM "
                        "and reachable for at least 99.9 %% of the prior (with --model: of the patients the estimate "
                        "allows, its prior times the anatomy prior), shown on fresh patients; "
                        "nominal = for the mean only (no population rule)")
    p.add_argument("--rest-model", choices=("edge-outward", "uniform"), default=None,
                   help="where the gimbals rest inside their counts, for the bound: edge-outward = acquire's default "
                        "outward approach (reading off by +-delta per gimbal, delta estimated with the axes and "
                        "marginalised here, plus a spread); uniform = anywhere in the count (simulate, "
                        "--approach direct). Default: the --session's '# servo_rest:' line, else edge-outward")
    p.add_argument("--rest-spread-counts", type=_float, default=None,
                   help="edge-outward: sd of the rest position around its offset, in gimbal counts (default "
                        "0.144 = uniform over the half count past the entry edge, conservative: a rig's "
                        "spread is unknown before its first session)")
    p.add_argument("--noise-deg", type=_float, default=0.0, help="extra reading noise to assume (deg)")
    p.add_argument("--backlash-deg", type=_float, default=0.0, help="gimbal play to assume (deg)")
    p.add_argument("--no-refine", action="store_true", help="greedy design only (skip the Ipopt refinement)")
    p.add_argument("--out", required=True, help="PATTERN.csv to write (psi_deg, theta_deg, t_s)")
    p.add_argument("--force", action="store_true", help="overwrite an existing pattern file")
    p.add_argument("--no-next", action="store_true", help=argparse.SUPPRESS)   # ankle-ocp session: it runs the next steps
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rom = Rom.parse(args.rom)
    small = [(n, v) for n, v in zip(("DF", "PF", "INV", "EV"), (rom.df, rom.pf, rom.inv, rom.ev)) if v < MIN_DESIGN_ROM_DEG]
    if small:
        raise BadInput(f"{small[0][0]} = {small[0][1]:g} deg: poses inside so small a ROM cannot determine the axes "
                       f"(at least {MIN_DESIGN_ROM_DEG:g} deg each)", where="--rom")
    if not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise BadInput(f"expected a positive duration in seconds, got {args.duration_s:g}", where="--duration-s")
    if not (math.isfinite(args.first_s) and args.first_s > 0):
        raise BadInput(f"expected a positive duration in seconds, got {args.first_s:g}", where="--first-s")
    settle = SETTLE_S if args.settle_s is None else args.settle_s
    if not (math.isfinite(settle) and settle >= 0):
        raise BadInput(f"expected a settle time >= 0 s, got {settle:g}", where="--settle-s")
    spacing = MIN_SPACING_DEG if args.min_spacing_deg is None else args.min_spacing_deg
    if not (math.isfinite(spacing) and spacing >= 0):
        raise BadInput(f"expected a spacing >= 0 deg, got {spacing:g}", where="--min-spacing-deg")
    for name, v in (("--noise-deg", args.noise_deg), ("--backlash-deg", args.backlash_deg)):
        if not (math.isfinite(v) and v >= 0):
            raise BadInput(f"expected a number >= 0, got {v:g}", where=name)
    if args.model:
        args.model = str(standard_input(args.model, "model"))        # a session folder: its model.json
    if args.session:
        args.session = str(standard_input(args.session, "session"))
    if args.session and not args.model:
        raise BadInput("--session needs --model (the model identified from that session)", where="--session")
    spread = EDGE_SPREAD_START_COUNTS if args.rest_spread_counts is None else args.rest_spread_counts
    if not (math.isfinite(spread) and 0 < spread <= 0.5):
        raise BadInput(f"expected a spread in (0, 0.5] counts, got {spread:g}", where="--rest-spread-counts")
    limits = RigLimits.load(args.rig)
    prior, kind = DEFAULT_PRIOR, ("cubature+mean" if args.prior == "population" else "mean")
    model = done = None
    if args.model:
        model = PatientModel.load(args.model)
        prior = prior_from_model(model)
    side = args.side or (model.side if model is not None else "right")
    if model is not None and side != model.side:
        print(f"warning: {args.model} was identified for the {model.side} foot, designing for the {side} foot",
              file=sys.stderr)
    if args.session:
        s1 = read_session(args.session)
        done = np.column_stack([s1.psi_deg, s1.theta_deg])
    rest = args.rest_model or (EncoderModel.for_session(s1.comments).rest if args.session else "edge-outward")
    enc = EncoderModel.paper(noise_deg=args.noise_deg, backlash_deg=args.backlash_deg, rest=rest,
                             **({"edge_coast_sd_counts": spread} if rest == "edge-outward" else {}))
    rest_line = ("measurement model: rest_model=edge-outward (acquire --approach outward): gimbal reading off by "
                 f"s*delta_g (delta_g unknown per gimbal, marginalised) + spread {spread:.3g} counts; platform "
                 "step/sqrt(12)" if rest == "edge-outward" else
                 "measurement model: rest_model=uniform: every reading uniform within its count (step/sqrt(12))")
    out = output_path(args.out, args.force, default_name="pattern.csv", kind="pattern")
    kw = dict(encoders=enc, prior_kind=kind, settle_s=settle, min_spacing_deg=spacing, refine=not args.no_refine,
              rom_on=args.rom_on)
    if model is not None:
        stage, budget = "sequential (stage 2)", args.duration_s
    elif args.one_shot or args.first_s >= args.duration_s:
        stage, budget = "one-shot", args.duration_s
    else:
        stage, budget = "two-stage, stage 1 of 2", args.first_s
    # the pattern must be safe along its path for 99.9 % of the patients it may meet, whatever --prior
    # the bound is averaged over: before any model exists anyone the population prior allows, after
    # it anyone the estimate allows (design refuses, exit 3, when that is not shown)
    with Progress("design") as bar:   # a spinner showing the current step (each can take a second or more)
        if model is not None:
            start = (0.0, 0.0) if args.start_from == "neutral" else None
            d = redesign_for_prior(prior, done if done is not None else np.empty((0, 2)), budget, rom, limits,
                                   side=side, progress=bar.say, start_deg=start, safe=args.rom_on == "all", **kw)
        else:
            safety = PopulationSafety() if args.rom_on == "all" else None
            d = design(rom, limits, budget, prior=prior, side=side, progress=bar.say, safety=safety, **kw)
        # the poses over the population the design was made safe for (with a model: the patients the
        # estimate allows, see estimate_population; its prior alone holds some no pattern can move)
        population, who = (estimate_population(prior), "the patients the estimate allows") if model is not None \
            else (prior, "the prior")
        bar.say(f"checking the ROM over a population drawn from {who}")
        pop = population_rom_excess(d.poses_deg, rom, population, side=side)
    safety_line = _safety_line(d.info.get("population_safety"))
    # with the rule the second stage is designed for the patients the estimate allows (redesign_for_prior)
    designed_for, prior_name = prior, ("model " + args.model if args.model else args.prior)
    if model is not None and args.rom_on == "all":
        designed_for, prior_name = estimate_population(prior), f"the patients model {args.model} allows (its prior x the anatomy prior)"
    try:                                # the published pattern, for comparison: some feet cannot follow it
        paper = crb(prior.mean_deg, paper_pattern(), enc)
        paper_text = f"paper pattern: {paper.ttj_sd_deg:.3f}, {paper.stj_sd_deg:.3f} deg"
    except SolverFailure:
        paper_text = "the paper pattern is not reachable for these axes"
    crit = ("inside the ROM for the prior mean and each mean +-2 sd point" if args.rom_on == "all"
            else "inside the ROM for the prior mean only")
    nom_excess = rom_excess_deg(prior.mean_deg, d.poses_deg, rom, side)
    # design() keeps the jerk-limited path between the poses (the sweep of acquire --continuous and
    # the stop-and-go route via the pre-poses) inside the ROM too, pulling the poses in when it bulges out
    path_excess, pulled_in = d.info["path_rom_excess_deg"], d.info["rom_margin_deg"]
    path_who = "every prior point" if args.rom_on == "all" else "the prior mean"
    pop_line = (f"ROM check over {pop['n']} patients drawn from {who}: {100 * pop['inside']:.1f} % stay inside, "
                f"95th percentile excess {pop['p95_deg']:.1f} deg, {100 * pop['unreachable']:.1f} % cannot reach "
                f"every pose")
    comments = [
        f"ankle-ocp design: A-optimal stop-and-go identification pattern ({stage}); side {side}",
        f"rom_deg DF,PF,INV,EV = {rom.df:g},{rom.pf:g},{rom.inv:g},{rom.ev:g}; duration budget {budget:g} s; "
        f"settle {settle:g} s; min spacing {spacing:g} deg",
        f"safety criterion: every pose {crit} (rom_on={args.rom_on}); nominal excess {nom_excess:.2f} deg at the "
        f"poses; along the path between them {path_excess:.2f} deg for {path_who} (poses pulled "
        f"{pulled_in:.2f} deg inside the ROM for it)",
        rest_line,
        pop_line,
        *([safety_line] if safety_line else []),
        f"prior: {prior_name} mean (tz,ty,pz,py) = {_degs(designed_for.mean_deg)} sd = {_degs(designed_for.sd_deg)}",
    ]
    if args.session:
        comments.append(f"first session {args.session}: {len(done)} poses, their information included")
    comments += [
        f"predicted bound (prior RMS): TTJ {d.expected_sd_deg['ttj']:.3f} deg, STJ {d.expected_sd_deg['stj']:.3f} deg; "
        f"nominal axes: TTJ {d.nominal_sd_deg['ttj']:.3f}, STJ {d.nominal_sd_deg['stj']:.3f} deg",
        f"{len(d.poses_deg)} poses, planned total {d.total_s:.2f} s (incl. return to neutral); t_s = planned arrival",
    ]
    write_pattern_csv(out, d.poses_deg, d.arrival_s, comments)
    print(f"{stage}: {len(d.poses_deg)} poses in {d.total_s:.1f} s (budget {budget:g} s), solver: {d.info['status']}, "
          f"{d.info['solve_time_s']:.1f} s")
    what = "all samples (first session + these)" if args.session else "these poses"
    print(f"predicted axis error (1 sigma, prior RMS) from {what}: TTJ {d.expected_sd_deg['ttj']:.3f} deg, "
          f"STJ {d.expected_sd_deg['stj']:.3f} deg")
    print(f"  nominal patient: TTJ {d.nominal_sd_deg['ttj']:.3f} deg, STJ {d.nominal_sd_deg['stj']:.3f} deg "
          f"({paper_text})")
    a, b = d.joint_range_deg["alpha"], d.joint_range_deg["beta"]
    print(f"  nominal joint angles: alpha {a[0]:.1f}..{a[1]:.1f} deg, beta {b[0]:.1f}..{b[1]:.1f} deg")
    print(f"safety: every pose {crit}; {pop_line}")
    if safety_line:
        print(f"  {safety_line}")
    print(f"  along the path between the poses ({path_who}): {path_excess:.2f} deg beyond the ROM"
          + (f" (the poses are kept {pulled_in:.2f} deg inside the ROM so that the moves between them stay "
             "inside too)" if pulled_in > 0 else ""))
    if path_excess > PATH_ROM_TOL_DEG:
        print(f"warning: the path between the poses still leaves the ROM by {path_excess:.2f} deg after "
              f"{len(d.info['path_attempts'])} designs; give a --rom that much inside the patient's range",
              file=sys.stderr)
    print(rest_line)
    if model is not None and done is None:
        print("warning: no --session given: the information already collected is not added to this design "
              "(give the first SESSION.csv with --session)", file=sys.stderr)
    print(f"wrote {out}")
    if args.no_next:
        pass
    elif stage.startswith("two-stage"):
        used = float(d.arrival_s[-1]) + settle
        rest = args.duration_s - d.total_s
        opts = (f" --rom {rom.text()}" if rom != DEFAULT_ROM else "") + f" --duration-s {args.duration_s:g}" \
            + f" --first-s {args.first_s:g}" + (" --side left" if side == "left" else "") \
            + (f" --rig-config {args.rig}" if args.rig else "")
        print(f"next, in one step (this design, both acquisitions, the second design and the joint identification, "
              f"into one session folder): ankle-ocp session --rig SERIAL_PORT{opts} --out DIR  (this pattern ends at "
              f"{used:.1f} s, back at neutral at {d.total_s:.1f} s; {rest:.1f} s remain for the second stage)")
        print(f"  a continuous second stage (smaller errors; the sd is less well calibrated) is by hand: ankle-ocp acquire "
              f"--pattern {out} --out FIRST.csv; ankle-ocp identify FIRST.csv --out MODEL.json; ankle-ocp design --model "
              f"MODEL.json --session FIRST.csv --duration-s {rest:.1f} --out REST.csv; ankle-ocp acquire --pattern "
              f"REST.csv --continuous --duration-s {rest:.1f} --out SECOND.csv; ankle-ocp identify SECOND.csv --out "
              "MODEL.json --force  (identified on its own)")
    elif model is not None:
        print(f"next: ankle-ocp acquire --pattern {out} --out SECOND.csv, then ankle-ocp identify "
              f"{args.session or 'FIRST.csv'} SECOND.csv --out MODEL.json --force; or sweep it continuously: "
              f"ankle-ocp acquire --pattern {out} --continuous --duration-s {budget:g} --out SECOND.csv, then "
              f"ankle-ocp identify SECOND.csv --out MODEL.json --force")
    return 0


def _safety_line(info: dict | None) -> str:
    """The population-safety figures in one line ('' without the rule)."""
    if not info or info.get("check") is None:
        return ""
    c = info["check"]
    return (f"population safety along the path (sweep and stop-and-go route, {c['path_points']} points): "
            f"{c['n']} fresh patients drawn from {info['population']} "
            f"(the design used {info['design_patients']} others, "
            f"seed {info['seed']}): {100 * c['inside']:.2f} % inside the ROM and reaching every point "
            f"({c['beyond']} beyond, {c['unreachable']} cannot follow; worst excursion {c['worst_deg']:.2f} deg); "
            f"unsafe fraction at most {100 * c['upper_bound']:.3f} % ({100 * c['confidence']:g} % Clopper-Pearson "
            f"upper bound): {100 * info['coverage']:g} % safe "
            + ("established" if info["established"] else "NOT established")
            + f"; that population: mean (tz,ty,pz,py) = {_degs(info['prior_mean_deg'])} "
              f"sd = {_degs(info['prior_sd_deg'])}")


def _degs(values) -> str:
    return ",".join(f"{v:.2f}" for v in values)
