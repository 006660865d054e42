"""The identification stage: one or more sessions of one foot → the patient model (MODEL.json).

:func:`identify` takes an :class:`IdentifyRequest` (session files, a session folder, or sessions
already in memory) and returns an :class:`IdentifyResult`: the identification (axes, their
covariance and cones), the model written, and the warnings about the data. A fit the data cannot
be right for is refused (:class:`~ankle_ocp.errors.Implausible`, exit 3) unless accepted.

A therapy run's log, or a continuous record beside other sessions, is identified jointly with the
sessions (identification.combined). With ``previous`` (the model these data refine) the result
carries the typed verdict (identification.refinement: accepted / disagrees / not better), written
into the model as its 'refinement' and warned about when the data disagree.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ankle_ocp.anatomy import clinical_angles
from ankle_ocp.app.cliutil import file_kind, output_path
from ankle_ocp.app.pipeline.common import QUIET, Controls
from ankle_ocp.app.session_folder import default_output, standard_input
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.errors import AnkleOcpError, BadInput, Implausible
from ankle_ocp.formats.runlog import RUN_LOG_ACQUISITION, read_run_log, run_log_session
from ankle_ocp.formats.session import CONTINUOUS, Session, combine_sessions, read_session
from ankle_ocp.model import (STJ_NOMINAL_DEG, TTJ_NOMINAL_DEG, PatientModel, axis_angle_between_deg, canonical_axis,
                             model_hash, record_metadata)
from identification.combined import identify_combined
from identification.continuous import identify_session
from identification.fit import identify as fit
from identification.refinement import Refinement, data_relation, refinement
from identification.robust import identify_robust

#: the most rows one identify takes: the fit holds per-row arrays of about 1.5 KB per row (parameters,
#: Jacobian blocks, the model's per-sample list), so this keeps a run within 2 GB of memory
MAX_SESSION_ROWS = 1_000_000
#: fewest samples that can determine the axes (as identification.fit.check_excitation)
MIN_SAMPLES = 4
#: chi2/dof of the typical sample (chi2/dof scaled by median/mean squared residual, so that a few
#: outliers do not count) above which the data cannot be degrees of this model. On the twin: a good
#: session 0.4, 1 deg backlash 13, 0.3 deg undeclared noise 52; gimbals in counts 190, swapped
#: column labels 14 to 38 (with an anatomy far outside the literature)
MISFIT_REFUSE = 100.0
#: chi2/dof above which an anatomy far outside the literature means mislabelled columns
MISFIT_SUSPECT = 10.0
#: "far outside the literature": beyond its observed range by this many of its sd
FAR_SD = 2.0


@dataclass(frozen=True)
class IdentifyRequest:
    """What to identify (the defaults are ``ankle-ocp identify``'s): ``sessions`` (CSV files, run
    logs, session folders, or :class:`~ankle_ocp.formats.session.Session` objects), identified
    together when several (each with its own gimbal rest offsets); ``out``: MODEL.json (a folder:
    its model.json; None: with a session folder its model.json, else not written)."""

    sessions: tuple[Any, ...]
    out: str | Path | None = None
    d_mm: float = 75.0
    estimator: str = "ml"
    loss: str = "l2"
    loss_scale: float = 3.0
    play: bool = False
    all_rows: bool = False
    side: str = "right"
    encoders: str = "paper"
    noise_deg: float = 0.0
    heel_sigma_mm: float | None = None
    patient_id: str | None = None
    rig_id: str | None = None
    force: bool = False
    accept_implausible: bool = False
    previous: str | Path | PatientModel | None = None   #: the model these data refine (its verdict is the result's)
    write: bool = True                       #: False: nothing is written (``out`` ignored)
    controls: Controls = QUIET


@dataclass(frozen=True)
class IdentifyResult:
    """The identification (:class:`identification.fit.Identification`: ``model``, ``sd_deg``,
    ``ci95_deg``, ``cov_axes_rad2`` ...), the session it was identified from (combined), the model
    file written and the warnings about the data."""

    request: IdentifyRequest
    identification: Any
    session: Session
    path: Path | None
    warnings: tuple[str, ...]
    source: str                              #: the session names, ' + ' between them

    @property
    def refinement(self) -> Refinement | None:
        """The verdict against ``request.previous`` (None without one)."""
        return self.identification.refinement

    @property
    def model(self) -> PatientModel:
        return self.identification.model

    @property
    def model_hash(self) -> str:
        return model_hash(self.model)

    @property
    def files(self) -> tuple[Path, ...]:
        return (self.path,) if self.path is not None else ()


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


def _check_whole(session: Session, name: str) -> list[str]:
    """Warnings about a session that may not be whole (given once the model is written, so that a
    refusal stays one line); refuse one that was cut off with fewer samples than identification
    needs (exit 2, naming the count)."""
    warns = session.warnings + session.header.completeness(session.n)
    cut = session.header.stopped is not None or session.header.complete is None
    if cut and session.n < MIN_SAMPLES and session.header.acquired:
        raise BadInput(f"only {session.n} sample(s) recorded before the acquisition was cut off; at least "
                       f"{MIN_SAMPLES} are needed (16 or more advisable): acquire the session again", file=name)
    return [f"warning: {name}: {w}" for w in warns]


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
        return [f"WARNING: {name}: anatomy far outside the literature: {far_txt}; check the "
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


def _data(resolved, names) -> list[dict] | None:
    """Each input file's name and sha256 (None when a session came from memory, not a file)."""
    if any(isinstance(s, Session) or not Path(s).is_file() for s in resolved):
        return None
    return [{"source": name, "sha256": hashlib.sha256(Path(s).read_bytes()).hexdigest()}
            for s, name in zip(resolved, names)]


def _load(item) -> tuple[Session, str, bool]:
    """The session, its name and whether it is a therapy run's log."""
    if isinstance(item, Session):
        return item, item.source, RUN_LOG_ACQUISITION in item.comments
    name = str(item)
    check_size(name)
    if file_kind(Path(item)) == "run log":
        return run_log_session(read_run_log(item)), name, True
    return read_session(item), name, False


def _disagreement(result, source: str) -> list[str]:
    """The warning when the data disagree with the model they refine (its typed verdict)."""
    ref = result.refinement
    if ref is None or not ref.disagrees:
        return []
    moved = "; ".join(f"{c.axis.upper()} moved {c.moved_deg:.2f} deg (cone of the change {c.allowed_deg:.2f} deg)"
                      for c in ref.changes if not c.within)
    return [f"WARNING: {source}: the data disagree with the model they refine ({moved}): check the strapping, the "
            "foot (--side) and the rig before using this model"]


def identify(req: IdentifyRequest) -> IdentifyResult:
    """Identify ``req.sessions`` and write the model (see the module docstring)."""
    if not req.sessions:
        raise BadInput("expected one or more session CSV files (or --batch FOLDER_OR_GLOB)", where="session")
    files = [s for s in req.sessions if not isinstance(s, Session)]
    resolved = [s if isinstance(s, Session) else standard_input(s, "session") for s in req.sessions]
    out = None
    if req.write and (req.out is not None or files):
        out = output_path(default_output(None if req.out is None else str(req.out), files), req.force,
                          default_name="model.json", kind="model JSON",
                          inputs=[s for s in resolved if not isinstance(s, Session)])
    loaded = [_load(s) for s in resolved]
    sessions, names, logs = [s for s, _, _ in loaded], [n for _, n, _ in loaded], [g for _, _, g in loaded]
    warnings = [w for s, name in zip(sessions, names) for w in _check_whole(s, name)]
    previous = req.previous
    if previous is not None and not isinstance(previous, PatientModel):
        previous = PatientModel.load(standard_input(previous, "model"))
    # a therapy run's log, or a continuous record beside other sessions: one joint fit of them all
    joint = any(logs) or (len(sessions) > 1 and any(s.header.acquisition == CONTINUOUS for s in sessions))
    source = " + ".join(names)
    session = replace(sessions[0], source=source) if joint else combine_sessions(sessions, names)
    # the paper's encoders with the rest model the session names (``# servo_rest: ...``, written by acquire)
    enc = (EncoderModel.for_session(session.comments, noise_deg=req.noise_deg) if req.encoders == "paper"
           else EncoderModel(None, None, noise_deg=req.noise_deg))
    if joint:
        for opt, given in (("--loss", req.loss != "l2"), ("--play", req.play)):
            if given:
                raise BadInput(f"{opt} is not available for a run log or a continuous record identified with other "
                               "sessions (their gimbal rest offsets are always estimated, with least squares)",
                               file=source, where=opt)
        result = identify_combined(sessions, names, enc, side=req.side, estimator=req.estimator, all_rows=req.all_rows)
    elif session.header.acquisition == CONTINUOUS:
        # every telemetry row of a sweep (acquire --continuous): platform lag estimated and compensated
        for opt, given in (("--loss", req.loss != "l2"), ("--play", req.play)):
            if given:
                raise BadInput(f"{opt} is not available for a continuous session (its gimbal rest offsets are "
                               "always estimated, with least squares)", file=source, where=opt)
        result = identify_session(session, enc, estimator=req.estimator, side=req.side,
                                  **({"max_rest_weight": None} if req.all_rows else {}))
    elif req.all_rows:
        raise BadInput("--all-rows is for a continuous session (acquire --continuous); a stop-and-go session "
                       "always uses every sample", file=source, where="--all-rows")
    elif req.loss != "l2" or req.play:
        if len(names) > 1:
            opt = "--loss" if req.loss != "l2" else "--play"
            raise BadInput(f"{opt} fits one pair of gimbal rest offsets, but {len(names)} sessions need a pair "
                           "each; identify them together with --loss l2 (no --play), or each on its own",
                           file=source, where=opt)
        if session.has_positions:
            raise BadInput("--loss/--play fit the orientation only; the session has heel positions "
                           "(use --loss l2 without --play, or drop the px_mm, py_mm, pz_mm columns)",
                           file=source, where="--loss")
        result = identify_robust(session, enc, estimator=req.estimator, loss=req.loss, scale=req.loss_scale,
                                 play=req.play, side=req.side)
    else:
        def alone(s):
            return fit(s, enc, d_mm=req.d_mm, side=req.side, estimator=req.estimator, heel_sigma_mm=req.heel_sigma_mm)

        result = alone(session)
        if len(sessions) > 1:   # how the axes and their cones moved from session to session (the report shows it)
            result.model.extra["sessions"] = [_session_axes(result.model, lambda s=s: alone(s), name, s.n)
                                              for s, name in zip(sessions, names)]
    data = _data(resolved, names)
    if data is not None:       # what the model was fitted to: a later refit's relation to it (data_relation)
        result.model.extra["data"] = data
    if previous is not None:
        result.refinement = refinement(previous, result.model, data_relation(previous, data))
        shown_as = "the previous model" if isinstance(req.previous, PatientModel) else str(req.previous)
        result.model.extra["refinement"] = {**result.refinement.to_dict(), "previous": shown_as,
                                            "previous_model_hash": model_hash(previous)}
    warnings += _disagreement(result, source)
    warnings += _check_plausible(result, source, req.accept_implausible)
    result.model.extra.update(record_metadata(req.patient_id, req.rig_id or session.header.rig_id))
    if out is not None:
        result.model.save(out)
    return IdentifyResult(req, result, session, out, tuple(warnings), source)
