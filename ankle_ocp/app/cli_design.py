"""``ankle-ocp design``: choose the acquisition poses that identify the axes best (PATTERN.csv).

The command translates its options into a :class:`~ankle_ocp.app.pipeline.DesignRequest` (whose
defaults are these options' defaults) and the :class:`~ankle_ocp.app.pipeline.DesignResult` into
printed lines; the design, its checks and the pattern's header are the pipeline's.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import fields, replace

from ankle_ocp.app.cliutil import Progress, old_rig_spelling, refuse_old_rig_spelling
from ankle_ocp.app.pipeline import Controls, DesignRequest, DesignResult, design
from ankle_ocp.rom import DEFAULT_ROM, Rom

D = DesignRequest()
#: the option of each field of a DesignRequest (how a request is typed: the session's hints)
FLAGS = {"rom": "--rom", "rig_config": "--rig-config", "duration_s": "--duration-s", "first_s": "--first-s",
         "one_shot": "--one-shot", "settle_s": "--settle-s", "min_spacing_deg": "--min-spacing-deg",
         "prior": "--prior", "model": "--model", "session": "--session", "start_from": "--start-from",
         "side": "--side", "rom_on": "--rom-on", "rest_model": "--rest-model",
         "rest_spread_counts": "--rest-spread-counts", "noise_deg": "--noise-deg", "backlash_deg": "--backlash-deg",
         "refine": "--no-refine"}


def _float(text: str) -> float:
    """Any number (range checks are the pipeline's, so the message can name the field)."""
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
    p.add_argument("--rig-config", metavar="RIG.toml", default=None,
                   help="gimbal limits (default: built-in limits, docs/formats.md#rig-toml)")
    old_rig_spelling(p)
    p.add_argument("--duration-s", type=_float, default=D.duration_s,
                   help=f"acquisition time budget in s (default {D.duration_s:g})")
    p.add_argument("--settle-s", type=_float, default=D.settle_s,
                   help=f"settle time at each pose in s (default {D.settle_s:g})")
    p.add_argument("--min-spacing-deg", type=_float, default=D.min_spacing_deg,
                   help=f"minimum distance between two poses in deg (default {D.min_spacing_deg:g})")
    p.add_argument("--prior", choices=("population", "nominal"), default="population",
                   help="population: expected bound over the anatomical prior (default); nominal: its mean only")
    p.add_argument("--first-s", type=_float, default=D.first_s,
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
    p.add_argument("--rest-spread-counts", type=_float, default=D.rest_spread_counts,
                   help="edge-outward: sd of the rest position around its offset, in gimbal counts (default "
                        "0.144 = uniform over the half count past the entry edge, conservative: a rig's "
                        "spread is unknown before its first session)")
    p.add_argument("--noise-deg", type=_float, default=0.0, help="extra reading noise to assume (deg)")
    p.add_argument("--backlash-deg", type=_float, default=0.0, help="gimbal play to assume (deg)")
    p.add_argument("--no-refine", action="store_true", help="greedy design only (skip the Ipopt refinement)")
    p.add_argument("--out", required=True,
                   help="PATTERN.csv to write (psi_deg, theta_deg, t_s; docs/formats.md#pattern-csv)")
    p.add_argument("--force", action="store_true", help="overwrite an existing pattern file")
    p.set_defaults(func=run)


def request(args: argparse.Namespace) -> DesignRequest:
    """The options as a design request."""
    refuse_old_rig_spelling(args, "design")
    return DesignRequest(out=args.out, rom=Rom.parse(args.rom), rig_config=args.rig_config, duration_s=args.duration_s,
                         first_s=args.first_s, one_shot=args.one_shot, settle_s=args.settle_s,
                         min_spacing_deg=args.min_spacing_deg, prior=args.prior, model=args.model,
                         session=args.session, start_from=args.start_from, side=args.side, rom_on=args.rom_on,
                         rest_model=args.rest_model, rest_spread_counts=args.rest_spread_counts,
                         noise_deg=args.noise_deg, backlash_deg=args.backlash_deg, refine=not args.no_refine,
                         force=args.force)


def words(req: DesignRequest) -> list[str]:
    """The command line that makes ``req`` (its options that differ from the defaults)."""
    out = ["design"]
    for f in fields(DesignRequest):
        v = getattr(req, f.name)
        if f.name not in FLAGS or v == f.default:
            continue
        flag = FLAGS[f.name]
        if isinstance(v, bool):
            out.append(flag)
        else:
            out += [flag, v.text() if isinstance(v, Rom) else f"{v:g}" if isinstance(v, float) else str(v)]
    return out + ["--out", str(req.out)]


def run(args: argparse.Namespace) -> int:
    req = request(args)
    with Progress("design") as bar:   # a spinner showing the current step (each can take a second or more)
        res = design(replace(req, controls=Controls(step=bar.say, warn=lambda line: print(line, file=sys.stderr))))
    print_result(res)
    print_next(res)
    return 0


def print_result(res: DesignResult) -> None:
    """The design in lines: what was designed, its predicted errors, its safety figures, its warnings."""
    d, req = res.design, res.request
    print(f"{res.stage}: {len(d.poses_deg)} poses in {d.total_s:.1f} s (budget {res.budget_s:g} s), solver: "
          f"{d.info.status}, {d.info.solve_time_s:.1f} s")
    what = "all samples (first session + these)" if res.n_done else "these poses"
    print(f"predicted axis error (1 sigma, prior RMS) from {what}: TTJ {d.expected_sd_deg['ttj']:.3f} deg, "
          f"STJ {d.expected_sd_deg['stj']:.3f} deg")
    paper = (f"paper pattern: {res.paper_sd_deg['ttj']:.3f}, {res.paper_sd_deg['stj']:.3f} deg"
             if res.paper_sd_deg is not None else "the paper pattern is not reachable for these axes")
    print(f"  nominal patient: TTJ {d.nominal_sd_deg['ttj']:.3f} deg, STJ {d.nominal_sd_deg['stj']:.3f} deg ({paper})")
    a, b = d.joint_range_deg["alpha"], d.joint_range_deg["beta"]
    print(f"  nominal joint angles: alpha {a[0]:.1f}..{a[1]:.1f} deg, beta {b[0]:.1f}..{b[1]:.1f} deg")
    print(f"safety: every pose {res.criterion}; {res.population_line}")
    if res.safety_line:
        print(f"  {res.safety_line}")
    excess, pulled_in = res.header.path_rom_excess_deg, res.header.rom_margin_deg
    print(f"  along the path between the poses ({res.path_who}): {excess:.2f} deg beyond the ROM"
          + (f" (the poses are kept {pulled_in:.2f} deg inside the ROM so that the moves between them stay "
             "inside too)" if pulled_in > 0 else ""))
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(res.rest_line)
    if res.path is not None:
        print(f"wrote {res.path}")


def print_next(res: DesignResult) -> None:
    """What to run next with this pattern."""
    d, req, out = res.design, res.request, res.path
    if res.stage.startswith("two-stage"):
        used = float(d.arrival_s[-1]) + req.settle_s
        rest = req.duration_s - d.total_s
        opts = (f" --rom {req.rom.text()}" if req.rom != DEFAULT_ROM else "") + f" --duration-s {req.duration_s:g}" \
            + f" --first-s {req.first_s:g}" + (" --side left" if res.side == "left" else "") \
            + (f" --rig-config {req.rig_config}" if req.rig_config else "")
        print(f"next, in one step (this design and its acquisition, then stages designed for the estimate while they "
              f"pay, and the joint identification, into one session folder): ankle-ocp session --rig SERIAL_PORT{opts} "
              f"--out DIR  (this pattern ends at {used:.1f} s, back at neutral at {d.total_s:.1f} s; {rest:.1f} s remain "
              "for the later stages)")
        print(f"  a continuous second stage (smaller errors; the sd is less well calibrated) is by hand: ankle-ocp acquire "
              f"--pattern {out} --out FIRST.csv; ankle-ocp identify FIRST.csv --out MODEL.json; ankle-ocp design --model "
              f"MODEL.json --session FIRST.csv --duration-s {rest:.1f} --out REST.csv; ankle-ocp acquire --pattern "
              f"REST.csv --continuous --duration-s {rest:.1f} --out SECOND.csv; ankle-ocp identify SECOND.csv --out "
              "MODEL.json --force  (identified on its own)")
    elif res.model is not None:
        print(f"next: ankle-ocp acquire --pattern {out} --out SECOND.csv, then ankle-ocp identify "
              f"{req.session or 'FIRST.csv'} SECOND.csv --out MODEL.json --force; or sweep it continuously: "
              f"ankle-ocp acquire --pattern {out} --continuous --duration-s {res.budget_s:g} --out SECOND.csv, then "
              f"ankle-ocp identify SECOND.csv --out MODEL.json --force")
