"""``ankle-ocp identify``: session CSV → model JSON, with a short human summary (the options as an
:class:`~ankle_ocp.app.pipeline.IdentifyRequest`, its result as printed lines)."""
from __future__ import annotations

import argparse
import sys
from dataclasses import fields, replace

from ankle_ocp.app.cliutil import non_negative, positive
from ankle_ocp.app.pipeline import IdentifyRequest, IdentifyResult, identify
from ankle_ocp.app.study import engine
from ankle_ocp.app.study.batch import run_batch
from identification.report_text import summary


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("identify", help="identify the TTJ and STJ axes from a session CSV",
                       description="Fit the two-hinge ankle model to every sample at once (CasADi + Ipopt) "
                                   "and write the model JSON with 95 % confidence cones.")
    p.add_argument("session", nargs="*",
                   help="session CSV, run log of 'ankle-ocp run' (its measured angles, as a continuous session) or session folder (psi_deg, theta_deg, phi_deg[, px_mm, py_mm, pz_mm][, t_s]); one that "
                        "says '# acquisition: continuous' (acquire --continuous) gets the platform "
                        "encoder's lag estimated and compensated first. Several sessions of one foot on one "
                        "rig (the two stages of a sequential design: FIRST.csv SECOND.csv) are identified "
                        "together, each with its own gimbal rest offsets")
    p.add_argument("--out", help="model JSON to write (default with a session folder: its model.json; with --batch: "
                                 "the output folder)")
    p.add_argument("--batch", default=None, metavar="FOLDER_OR_GLOB",
                   help="identify every session CSV in FOLDER (recursively) or matching GLOB, one model each, "
                        "on Dask; writes DIR/models/ and DIR/identify.csv (a failed session is a row of the table)")
    engine.add_options(p)
    p.add_argument("--d-mm", type=positive, default=75.0,
                   help="distance medial malleolus to floor: bound on L1 + L2 (default 75 mm)")
    p.add_argument("--estimator", choices=("ml", "paper"), default="ml",
                   help="ml: each encoder weighted by its own resolution (default); paper: the paper's "
                        "equal-weight Frobenius distance")
    p.add_argument("--loss", choices=("l2", "huber", "cauchy"), default="l2",
                   help="loss on each sample's whitened residual: l2 = least squares (default); huber / cauchy "
                        "resist outliers (orientation only; identification.robust)")
    p.add_argument("--loss-scale", type=positive, default=3.0,
                   help="robust loss scale in whitened units (default 3)")
    p.add_argument("--play", action="store_true",
                   help="also estimate per-gimbal backlash offsets that depend on the approach direction "
                        "(orientation only; identification.robust)")
    p.add_argument("--all-rows", action="store_true",
                   help="continuous session: fit every row, also those where a gimbal waits in its count "
                        "(default: refit without them when enough rows remain and they determine the axes "
                        "about as well; their rest error is poorly modelled)")
    p.add_argument("--previous", default=None, metavar="MODEL.json",
                   help="the model these data refine (e.g. the patient's last accepted one): the refit's verdict "
                        "against it (accepted / disagrees / not better, on each axis' change against its cone) is "
                        "written into the model (default with sessions and a run log: the sessions' fit alone)")
    p.add_argument("--side", choices=("right", "left"), default="right", help="which foot is in the rig")
    p.add_argument("--encoders", choices=("paper", "exact"), default="paper",
                   help="measurement model for the weights (default: the paper's encoders)")
    p.add_argument("--noise-deg", type=non_negative, default=0.0, help="extra reading noise to assume (deg)")
    p.add_argument("--heel-sigma-mm", type=positive, default=None, help="heel-position resolution (default 0.05 mm)")
    p.add_argument("--patient-id", default=None, help="pseudonymous patient id stored in the model (no names)")
    p.add_argument("--rig-id", default=None, help="id of the rig the session was recorded on (default: from the session comments, else 'unknown')")
    p.add_argument("--force", action="store_true", help="overwrite an existing model file")
    p.add_argument("--accept-implausible", action="store_true",
                   help="write the model even when the misfit or the anatomy says the data cannot be right "
                        "(default: refuse, exit 3)")
    p.set_defaults(func=run)


def request(args: argparse.Namespace) -> IdentifyRequest:
    """The options as an identification request."""
    return IdentifyRequest(tuple(args.session), args.out, d_mm=args.d_mm, estimator=args.estimator, loss=args.loss,
                           loss_scale=args.loss_scale, play=args.play, all_rows=args.all_rows, side=args.side,
                           encoders=args.encoders, noise_deg=args.noise_deg, heel_sigma_mm=args.heel_sigma_mm,
                           patient_id=args.patient_id, rig_id=args.rig_id, force=args.force,
                           accept_implausible=args.accept_implausible, previous=args.previous)


#: the option of each field of an IdentifyRequest (how a request is typed: the session's hints)
FLAGS = {"d_mm": "--d-mm", "estimator": "--estimator", "loss": "--loss", "loss_scale": "--loss-scale", "play": "--play",
         "all_rows": "--all-rows", "side": "--side", "encoders": "--encoders", "noise_deg": "--noise-deg",
         "heel_sigma_mm": "--heel-sigma-mm", "patient_id": "--patient-id", "rig_id": "--rig-id",
         "accept_implausible": "--accept-implausible", "previous": "--previous"}


def words(req: IdentifyRequest) -> list[str]:
    """The command line that makes ``req`` (its options that differ from the defaults)."""
    out = ["identify", *map(str, req.sessions)]
    for f in fields(IdentifyRequest):
        v = getattr(req, f.name)
        if f.name in FLAGS and v != f.default:
            out += [FLAGS[f.name]] if isinstance(v, bool) else [FLAGS[f.name], f"{v:g}" if isinstance(v, float) else str(v)]
    return out + ["--out", str(req.out)]


def run(args: argparse.Namespace) -> int:
    if args.batch is not None:
        return run_batch(args, replace(request(args), sessions=()))
    res = identify(request(args))
    print_result(res)
    return 0


def print_result(res: IdentifyResult) -> None:
    """The warnings about the data (stderr), the identification's summary and the file written."""
    for w in res.warnings:
        print(f"ankle-ocp identify: {w}", file=sys.stderr)
    print(summary(res.identification, res.session.source))
    print(f"wrote {res.path}")
