"""``ankle-ocp identify``: session CSV → model JSON, with a short human summary."""
from __future__ import annotations

import argparse
import os
from dataclasses import replace
import sys
from pathlib import Path

import numpy as np

from ankle_ocp.app.cliutil import file_kind, non_negative, output_path, positive
from ankle_ocp.app.study import engine
from ankle_ocp.app.study.batch import run_batch
from ankle_ocp.app.session_folder import default_output, standard_input
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.anatomy import clinical_angles
from ankle_ocp.errors import AnkleOcpError, BadInput, Implausible
from ankle_ocp.formats.runlog import read_run_log, run_log_session
from ankle_ocp.formats.session import CONTINUOUS, combine_sessions, read_session
from ankle_ocp.model import (STJ_NOMINAL_DEG, TTJ_NOMINAL_DEG, PatientModel, axis_angle_between_deg, canonical_axis,
                             record_metadata)
from identification.combined import identify_combined
from identification.continuous import identify_session
from identification.fit import identify
from identification.refinement import refinement
from identification.report_text import summary
from identification.robust import identify_robust


#: the most rows one identify takes: the fit holds per-row arrays of about 1.5 KB per row (parameters,
#: Jacobian blocks, the model's per-sample list), so this keeps a run within 2 GB of memory
MAX_SESSION_ROWS = 1_000_000


def check_size(path: str) -> None:
    """Refuse, before reading it, a session with more rows than ``MAX_SESSION_ROWS``."""
    try:
        size = os.path.getsize(path)
    except OSError:
        return  # the reader reports a missing file
    if size < 16 * MAX_SESSION_ROWS:  # fewer bytes than the shortest rows could fill
        return
    with open(path, "rb") as fh:
        rows = sum(buf.count(b"\n") for buf in iter(lambda: fh.read(1 << 24), b""))
    if rows > MAX_SESSION_ROWS + 64:
        raise BadInput(f"about {rows:,} rows, more than identify takes ({MAX_SESSION_ROWS:,} rows, to stay within 2 GB "
                       f"of memory); identify a spread subset of the rows (e.g. one row in {-(-rows // MAX_SESSION_ROWS)})",
                       file=path)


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


#: fewest samples that can determine the axes (as identification.fit.check_excitation)
MIN_SAMPLES = 4


def _check_whole(session, name: str) -> list[str]:
    """Warnings about a session that may not be whole (printed once the model is written, so that a
    refusal stays one line); refuse one that was cut off with fewer samples than identification
    needs (exit 2, naming the count)."""
    warns = session.warnings + session.header.completeness(session.n)
    cut = session.header.stopped is not None or session.header.complete is None
    if cut and session.n < MIN_SAMPLES and any(c.startswith("acquired by") for c in session.comments):
        raise BadInput(f"only {session.n} sample(s) recorded before the acquisition was cut off; at least "
                       f"{MIN_SAMPLES} are needed (16 or more advisable): acquire the session again", file=name)
    return [f"ankle-ocp identify: warning: {name}: {w}" for w in warns]


#: chi2/dof of the typical sample (chi2/dof scaled by median/mean squared residual, so that a few
#: outliers do not count) above which the data cannot be degrees of this model. On the twin: a good
#: session 0.4, 1 deg backlash 13, 0.3 deg undeclared noise 52; gimbals in counts 190, swapped
#: column labels 14 to 38 (with an anatomy far outside the literature)
MISFIT_REFUSE = 100.0
#: chi2/dof above which an anatomy far outside the literature means mislabelled columns
MISFIT_SUSPECT = 10.0
#: "far outside the literature": beyond its observed range by this many of its sd
FAR_SD = 2.0


def _check_plausible(result, name: str, accept: bool) -> list[str]:
    """Refuse (exit 3, naming the likely cause) a fit the data cannot be right for; warn loudly
    about an anatomy far outside the literature."""
    m = result.model
    ratio = float((m.extra.get("fit") or {}).get("residual_variance_ratio", 1.0))
    res = getattr(result, "rotation_residual_deg", None)
    res = np.asarray(res if res is not None else [], float)
    if res.size >= 4 and np.mean(res ** 2) > 0:
        # the misfit of the typical sample, not of a few outliers (a robust loss handles those)
        ratio *= float(np.median(res ** 2) / np.mean(res ** 2))
    far = [a for a in clinical_angles(m.ttj_axis(), m.stj_axis())
           if a.value_deg > a.high_deg + FAR_SD * a.sd_deg or a.value_deg < a.low_deg - FAR_SD * a.sd_deg]
    far_txt = "; ".join(f"{a.name} {a.value_deg:.1f} deg (literature {a.low_deg:g} to {a.high_deg:g})" for a in far)
    why = None
    if ratio > MISFIT_REFUSE:
        why = (f"the model misfits every sample {ratio:.0f}-fold (chi2/dof of the typical sample {ratio:.0f}, about 1 "
               "expected): the angles "
               "are likely not degrees (raw encoder counts?) or the columns are mislabelled")
    elif ratio > MISFIT_SUSPECT and far:
        why = (f"chi2/dof of the typical sample {ratio:.1f} (about 1 expected) and an anatomy far outside the literature ({far_txt}): "
               "the columns psi_deg, theta_deg, phi_deg are likely swapped or mislabelled")
    if why and not accept:
        raise Implausible(f"{name}: {why}; no model written (--accept-implausible writes it anyway)")
    if far:
        return [f"ankle-ocp identify: WARNING: {name}: anatomy far outside the literature: {far_txt}; check the "
                "session's column labels, the foot side (--side) and the rig"]
    return []


def _session_axes(combined, fit_alone, name: str, n: int) -> dict:
    """One combined session identified on its own: its axes, cones and angle to the combined axes."""
    entry: dict = {"source": name, "n_samples": n}
    try:
        alone = fit_alone().model
    except AnkleOcpError as exc:       # too few or too poor samples alone: say so, keep the combined model
        return {**entry, "error": str(exc)}
    for key, u, v, ci in (("ttj", alone.ttj_axis(), combined.ttj_axis(), alone.ttj_ci95_deg),
                          ("stj", alone.stj_axis(), combined.stj_axis(), alone.stj_ci95_deg)):
        z, y = ("theta_z_deg", "theta_y_deg") if key == "ttj" else ("phi_z_deg", "phi_y_deg")
        _, cz, cy = canonical_axis(u, TTJ_NOMINAL_DEG if key == "ttj" else STJ_NOMINAL_DEG)
        entry[key] = {z: cz, y: cy, "ci95_deg": ci, "to_combined_deg": axis_angle_between_deg(u, v)}
    return entry


def run(args: argparse.Namespace) -> int:
    if args.batch is not None:
        return run_batch(args, identify_file)
    result, session, warnings, out = identify_file(args)
    for w in warnings:
        print(w, file=sys.stderr)
    print(summary(result, session.source))
    print(f"wrote {out}")
    return 0


def identify_file(args: argparse.Namespace):
    """Identify ``args.session`` and write the model: (identification, session, warnings, model path)."""
    if not args.session:
        raise BadInput("expected one or more session CSV files (or --batch FOLDER_OR_GLOB)", where="session")
    given = args.session
    args.session = [standard_input(f, "session") for f in given]
    out = output_path(default_output(args.out, given), args.force, default_name="model.json", kind="model JSON",
                      inputs=args.session)
    names = [str(f) for f in args.session]
    for name in names:
        check_size(name)
    logs = [file_kind(Path(f)) == "run log" for f in args.session]
    sessions = [run_log_session(read_run_log(f)) if log else read_session(f) for f, log in zip(args.session, logs)]
    warnings = [w for s, name in zip(sessions, names) for w in _check_whole(s, name)]
    previous = PatientModel.load(standard_input(args.previous, "model")) if args.previous else None
    # a therapy run's log, or a continuous record beside other sessions: one joint fit of them all
    joint = any(logs) or (len(sessions) > 1 and any(s.header.acquisition == CONTINUOUS for s in sessions))
    session = replace(sessions[0], source=" + ".join(names)) if joint else combine_sessions(sessions, names)
    args.session = " + ".join(names)
    # the paper's encoders with the rest model the session names (``# servo_rest: ...``, written by acquire)
    enc = (EncoderModel.for_session(session.comments, noise_deg=args.noise_deg) if args.encoders == "paper"
           else EncoderModel(None, None, noise_deg=args.noise_deg))
    if joint:
        for opt, given in (("--loss", args.loss != "l2"), ("--play", args.play)):
            if given:
                raise BadInput(f"{opt} is not available for a run log or a continuous record identified with other "
                               "sessions (their gimbal rest offsets are always estimated, with least squares)",
                               file=str(args.session), where=opt)
        result = identify_combined(sessions, names, enc, side=args.side, estimator=args.estimator,
                                   all_rows=args.all_rows)
    elif session.header.acquisition == CONTINUOUS:
        # every telemetry row of a sweep (acquire --continuous): platform lag estimated and compensated

        for opt, given in (("--loss", args.loss != "l2"), ("--play", args.play)):
            if given:
                raise BadInput(f"{opt} is not available for a continuous session (its gimbal rest offsets are "
                               "always estimated, with least squares)", file=str(args.session), where=opt)
        result = identify_session(session, enc, estimator=args.estimator, side=args.side,
                                  **({"max_rest_weight": None} if args.all_rows else {}))
    elif args.all_rows:
        raise BadInput("--all-rows is for a continuous session (acquire --continuous); a stop-and-go session "
                       "always uses every sample", file=str(args.session), where="--all-rows")
    elif getattr(args, "loss", "l2") != "l2" or getattr(args, "play", False):
        if len(names) > 1:
            opt = "--loss" if args.loss != "l2" else "--play"
            raise BadInput(f"{opt} fits one pair of gimbal rest offsets, but {len(names)} sessions need a pair "
                           "each; identify them together with --loss l2 (no --play), or each on its own",
                           file=args.session, where=opt)

        if session.has_positions:
            raise BadInput("--loss/--play fit the orientation only; the session has heel positions "
                           "(use --loss l2 without --play, or drop the px_mm, py_mm, pz_mm columns)",
                           file=str(args.session), where="--loss")
        result = identify_robust(session, enc, estimator=args.estimator, loss=args.loss, scale=args.loss_scale,
                                 play=args.play, side=args.side)
    else:
        result = identify(session, enc, d_mm=args.d_mm, side=args.side, estimator=args.estimator,
                          heel_sigma_mm=args.heel_sigma_mm)
        if len(sessions) > 1:   # how the axes and their cones moved from session to session (the report shows it)
            result.model.extra["sessions"] = [
                _session_axes(result.model, lambda s=s: identify(s, enc, d_mm=args.d_mm, side=args.side,
                                                                 estimator=args.estimator,
                                                                 heel_sigma_mm=args.heel_sigma_mm), name, s.n)
                for s, name in zip(sessions, names)]
    if previous is not None:   # nested: the previous model came from the sessions given here too
        result.refinement = refinement(previous, result.model, nested=not all(logs))
        result.model.extra["refinement"] = {**result.refinement.to_dict(), "previous": str(args.previous)}
    if result.refinement is not None and result.refinement.disagrees:
        moved = "; ".join(f"{c.axis.upper()} moved {c.moved_deg:.2f} deg (cone of the change {c.allowed_deg:.2f} deg)"
                          for c in result.refinement.changes if not c.within)
        warnings.append(f"ankle-ocp identify: WARNING: {args.session}: the data disagree with the model they refine "
                        f"({moved}): check the strapping, the foot (--side) and the rig before using this model")
    warnings += _check_plausible(result, args.session, args.accept_implausible)
    result.model.extra.update(record_metadata(args.patient_id, args.rig_id or session.header.rig_id))
    result.model.save(out)
    return result, session, warnings, out
