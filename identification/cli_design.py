"""``ankle-ocp design``: choose the acquisition poses that identify the axes best (PATTERN.csv)."""
from __future__ import annotations

import argparse
import math

from ankle_ocp.cliutil import output_path
from ankle_ocp.errors import BadInput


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
    p.add_argument("--rom", default="20,40,30,15",
                   help="patient range of motion DF,PF,INV,EV in degrees (default 20,40,30,15)")
    p.add_argument("--rig", default=None, help="RIG.toml with the gimbal limits (default: built-in limits)")
    p.add_argument("--duration-s", type=_float, default=60.0, help="acquisition time budget in s (default 60)")
    p.add_argument("--settle-s", type=_float, default=None, help="settle time at each pose in s (default 0.3)")
    p.add_argument("--min-spacing-deg", type=_float, default=None,
                   help="minimum distance between two poses in deg (default 1.5)")
    p.add_argument("--prior", choices=("population", "nominal"), default="population",
                   help="population: expected bound over the anatomical prior (default); nominal: its mean only")
    p.add_argument("--model", default=None,
                   help="MODEL.json of a first identification: design for that estimate and its uncertainty "
                        "(sequential design) instead of the population prior")
    p.add_argument("--noise-deg", type=_float, default=0.0, help="extra reading noise to assume (deg)")
    p.add_argument("--backlash-deg", type=_float, default=0.0, help="gimbal play to assume (deg)")
    p.add_argument("--no-refine", action="store_true", help="greedy design only (skip the Ipopt refinement)")
    p.add_argument("--out", required=True, help="PATTERN.csv to write (psi_deg, theta_deg, t_s)")
    p.add_argument("--force", action="store_true", help="overwrite an existing pattern file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.encoders import EncoderModel
    from hil.patterns import paper_pattern
    from identification.design import MIN_SPACING_DEG, SETTLE_S, Rom, design, write_pattern_csv
    from identification.fisher import DEFAULT_PRIOR, crb
    from identification.sequential import prior_from_model
    from trajectories.limits import RigLimits

    rom = Rom.parse(args.rom)
    if not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise BadInput(f"expected a positive duration in seconds, got {args.duration_s:g}", where="--duration-s")
    settle = SETTLE_S if args.settle_s is None else args.settle_s
    if not (math.isfinite(settle) and settle >= 0):
        raise BadInput(f"expected a settle time >= 0 s, got {settle:g}", where="--settle-s")
    spacing = MIN_SPACING_DEG if args.min_spacing_deg is None else args.min_spacing_deg
    if not (math.isfinite(spacing) and spacing >= 0):
        raise BadInput(f"expected a spacing >= 0 deg, got {spacing:g}", where="--min-spacing-deg")
    for name, v in (("--noise-deg", args.noise_deg), ("--backlash-deg", args.backlash_deg)):
        if not (math.isfinite(v) and v >= 0):
            raise BadInput(f"expected a number >= 0, got {v:g}", where=name)
    limits = RigLimits.load(args.rig)
    out = output_path(args.out, args.force)
    enc = EncoderModel.paper(noise_deg=args.noise_deg, backlash_deg=args.backlash_deg)
    prior, kind = DEFAULT_PRIOR, ("cubature+mean" if args.prior == "population" else "mean")
    if args.model:
        from ankle_ocp.model import PatientModel

        prior = prior_from_model(PatientModel.load(args.model))
    d = design(rom, limits, args.duration_s, encoders=enc, prior=prior, prior_kind=kind, settle_s=settle,
               min_spacing_deg=spacing, refine=not args.no_refine)
    paper = crb(prior.mean_deg, paper_pattern(), enc)
    comments = [
        "ankle-ocp design: A-optimal stop-and-go identification pattern",
        f"rom_deg DF,PF,INV,EV = {rom.df:g},{rom.pf:g},{rom.inv:g},{rom.ev:g}; duration budget {args.duration_s:g} s; "
        f"settle {settle:g} s; min spacing {spacing:g} deg",
        f"prior: {'model ' + args.model if args.model else args.prior} mean (tz,ty,pz,py) = "
        + ",".join(f"{v:.2f}" for v in prior.mean_deg) + " sd = " + ",".join(f"{v:.2f}" for v in prior.sd_deg),
        f"predicted bound (prior RMS): TTJ {d.expected_sd_deg['ttj']:.3f} deg, STJ {d.expected_sd_deg['stj']:.3f} deg; "
        f"nominal axes: TTJ {d.nominal_sd_deg['ttj']:.3f}, STJ {d.nominal_sd_deg['stj']:.3f} deg",
        f"{len(d.poses_deg)} poses, planned total {d.total_s:.2f} s (incl. return to neutral); t_s = planned arrival",
    ]
    write_pattern_csv(d, out, comments)
    print(f"{len(d.poses_deg)} poses in {d.total_s:.1f} s (budget {args.duration_s:g} s), solver: {d.info['status']}")
    print(f"predicted axis error (1 sigma, prior RMS): TTJ {d.expected_sd_deg['ttj']:.3f} deg, "
          f"STJ {d.expected_sd_deg['stj']:.3f} deg")
    print(f"  nominal patient: TTJ {d.nominal_sd_deg['ttj']:.3f} deg, STJ {d.nominal_sd_deg['stj']:.3f} deg "
          f"(paper pattern: {paper.ttj_sd_deg:.3f}, {paper.stj_sd_deg:.3f} deg)")
    a, b = d.joint_range_deg["alpha"], d.joint_range_deg["beta"]
    print(f"  nominal joint angles: alpha {a[0]:.1f}..{a[1]:.1f} deg, beta {b[0]:.1f}..{b[1]:.1f} deg")
    print(f"wrote {out}")
    return 0
