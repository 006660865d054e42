"""``ankle-ocp calibrate-rest``: identified models of one rig → the rig's servo-rest prior in RIG.toml."""
from __future__ import annotations

import argparse
import datetime as _dt

from ankle_ocp.cliutil import output_path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate-rest", help="calibrate the rig's gimbal rest prior from identified sessions",
                       description="Pool the gimbal rest offsets that identify estimated in several models of one "
                                   "rig (stop-and-go sessions, outward approach) into the prior identify --rig and "
                                   "design --rig use: the mean coast per gimbal and its spread between sessions "
                                   "(random effects). Written as a [servo_rest] table of RIG.toml.")
    p.add_argument("models", nargs="+", help="model JSONs identified on this rig (identify's output)")
    p.add_argument("--rig", default=None, help="RIG.toml to start from (its other tables and comments are kept)")
    p.add_argument("--out", required=True, help="RIG.toml to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing file (e.g. --out the same as --rig)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ankle_ocp.csvtext import read_text
    from hil.rest_calibration import (MAX_DATA_SD_COUNTS, MIN_ACQUISITIONS, pool_rest_offsets, read_rest_estimates,
                                      rig_text_with)
    from trajectories.limits import RigLimits

    base = ""
    if args.rig is not None:
        RigLimits.load(args.rig)                      # a broken rig file is reported before anything is pooled
        base = read_text(args.rig, "rig file")
    estimates = [e for m in args.models for e in read_rest_estimates(m)]
    prior, detail = pool_rest_offsets(estimates)
    out = output_path(args.out, args.force)
    today = _dt.date.today().isoformat()
    comment = [f"Servo rest of this rig's gimbals, calibrated by ankle-ocp calibrate-rest on {today} from",
               f"{len(estimates)} acquisitions in {len(args.models)} models (random-effects mean; sd = spread between",
               "sessions + the mean's uncertainty). identify --rig and design --rig use it as the coast prior."]
    out.write_text(rig_text_with(base, prior, comment))
    print(f"pooled {len(estimates)} acquisitions from {len(args.models)} models")
    for i, g in enumerate(("psi", "theta")):
        d = detail[g]
        if not d["calibrated"]:
            print(f"  {g:5s} not calibrated: {d['used']} of {d['used'] + d['left_out']} acquisitions pin its rest "
                  f"offset to {MAX_DATA_SD_COUNTS:.2f} count or better by their data alone (at least "
                  f"{MIN_ACQUISITIONS} needed); keeps the built-in prior {prior.coast_counts[i]:.3f} +- "
                  f"{prior.coast_sd_counts[i]:.3f} counts")
            continue
        print(f"  {g:5s} coast {d['coast_counts']:.3f} counts past the entry edge (rest offset "
              f"{0.5 - d['coast_counts']:.3f}); between sessions sd {d['between_sd_counts']:.3f}, mean +- "
              f"{d['mean_sd_counts']:.3f} -> prior sd {prior.coast_sd_counts[i]:.3f} counts; {d['used']} used"
              + (f", {d['left_out']} left out (their data alone pin it to worse than {MAX_DATA_SD_COUNTS:.2f} "
                 "count)" if d["left_out"] else ""))
    print(f"wrote {out}  (use: ankle-ocp identify ... --rig {out}; ankle-ocp design ... --rig {out})")
    return 0
