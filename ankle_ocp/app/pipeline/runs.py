"""The therapy stage: a plan run on the rig, guarded in joint space, logged.

:func:`run` takes a :class:`RunRequest` and returns a :class:`RunResult`: how the run ended
(completed, stopped by a check or the rig, stopped by the operator), the run log and the report
(tracking, off-axis motion, how close the foot came to the envelope). Before the rig is opened
the plan is checked against its summary: the samples' hash, the rig limits, the model it was
planned for and the ROM (:func:`check_binding`), and every setpoint against the envelope.

With a ``patient`` the record guards the run first (:meth:`Record.guard_run`, before the rig is
opened): the plan must be registered for this patient, for the patient's latest accepted model (an
older one of the patient's only when ``model`` names it), and no wider than the patient's current
ROM in the record, whatever the summary says; the run-time envelope is then that ROM about the
model's axes, and the run's log is registered as a run of the plan's visit, however the run ended.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ankle_ocp.app.cliutil import output_path
from ankle_ocp.app.pipeline.acquisitions import check_envelope
from ankle_ocp.app.pipeline.common import (QUIET, Controls, Outcome, RigSpec, check_current_limit, connected,
                                          consistency_for)
from ankle_ocp.app.pipeline.records import PatientRef, Recorded, register, with_record
from ankle_ocp.app.pipeline.identifications import IdentifyRequest, IdentifyResult, identify
from ankle_ocp.app.session_folder import FILES, SessionFolder, default_output, standard_input
from ankle_ocp.envelope import Envelope, ModelEnvelope, PopulationEnvelope
from ankle_ocp.errors import AnkleOcpError, BadInput
from ankle_ocp.formats.plan import Plan, read_plan, samples_hash, summary_path
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, check_compatibility, check_physical, model_hash
from ankle_ocp.rom import END_RANGE, Rom
from hil.base import Rig
from hil.executor import DEFAULT_TRACKING_LIMIT_DEG, RunAborted, RunReport, run_plan, stop_message
from hil.stream import OperatorStop
from trajectories.paths import GimbalMap

#: a larger tracking limit would switch the check off in effect (the servo is far off its command)
MAX_TRACKING_LIMIT_DEG = 10.0
#: how far (deg) the CSV's alpha/beta may be from the joint angles its psi/theta imply, and
#: beyond the summary's ROM: the CSV's 9 decimals are far finer; an edit of 0.05 deg is not a plan
JOINT_TOL_DEG = 0.05
#: the end-range speed a plan file may reach (its samples' first differences; the planner's are within 1.0)
END_RANGE_TOL = 1.02
SUMMARY_KEYS = ("plan_samples_hash", "model_hash", "limits", "rom_deg")


@dataclass(frozen=True)
class RunRequest:
    """What to run: ``plan`` (PLAN.csv of ``ankle-ocp plan``, or a session folder) on ``rig`` (its
    ``side`` and ``rig_id`` are checked against the model's), logged to ``log`` (None: the session
    folder's run_log.csv); ``model``: MODEL.json (default: the one recorded in the plan's summary);
    ``current_limit_a``: each motor's current limit this session (None: the host's default). On the
    twin or the emulator the simulated foot is the model's side unless ``rig.side`` says otherwise;
    ``patient``: the record guards the run and keeps its log (module docstring)."""

    plan: str | Path
    rig: RigSpec
    log: str | Path | None = None
    model: str | None = None
    tracking_limit_deg: float = DEFAULT_TRACKING_LIMIT_DEG
    current_limit_a: float | None = None
    force: bool = False
    controls: Controls = QUIET
    patient: PatientRef | None = None


@dataclass(frozen=True)
class RunResult:
    """How the run ended, its report (:class:`hil.executor.RunReport`) and what it was bound to."""

    request: RunRequest
    outcome: Outcome
    report: RunReport | None
    log_path: Path
    plan_path: Path
    model_path: str | None
    model_hash: str | None
    plan_hash: str
    envelope: str
    message: str | None = None                #: the one line of a stop
    rom: Rom | None = None                    #: the ROM the run was guarded with (the record's, with a patient)
    recorded: Recorded | None = None          #: with a patient: the run's registration (or why it failed)
    #: with a patient, a completed run: the log identified with the visit's sessions (its typed verdict
    #: against the run's model, ``refinement.refinement``) and its registration as the next model
    refinement: IdentifyResult | None = None
    refined: Recorded | None = None
    refine_error: str | None = None           #: why the run's data could not refine the model

    @property
    def stop_reason(self) -> str | None:
        return None if self.report is None else self.report.stop_reason

    @property
    def files(self) -> tuple[Path, ...]:
        return (self.log_path,) if self.log_path.exists() else ()


def find_model(plan_path: Path, explicit: str | None):
    """(model, its path) given, else the one the plan's summary records (found beside the plan), else (None, None)."""
    if explicit is not None:
        return PatientModel.load(explicit), explicit
    sp = summary_path(plan_path)
    if not sp.exists():
        return None, None
    try:
        recorded = json.loads(sp.read_text()).get("model")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return None, None
    if not recorded:
        return None, None
    for cand in (Path(recorded), plan_path.parent / recorded, plan_path.parent / Path(recorded).name):
        if cand.is_file():
            try:
                return PatientModel.load(cand), str(cand)
            except BadInput:
                return None, None
    return None, None


def read_summary(plan_path: Path) -> dict:
    sp = summary_path(plan_path)
    if not sp.is_file():
        raise BadInput(f"the plan has no summary {sp.name} (written by 'ankle-ocp plan' beside it): "
                       "cannot tell which model, ROM and rig it was planned for", file=str(plan_path))
    try:
        s = json.loads(sp.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"not the planner's summary JSON ({exc.__class__.__name__})", file=str(sp)) from None
    if not isinstance(s, dict):
        raise BadInput("expected a JSON object (the planner's summary)", file=str(sp))
    missing = [k for k in SUMMARY_KEYS if k not in s]
    if missing:
        raise BadInput(f"the summary lacks {', '.join(missing)} (made by an older planner?): re-plan", file=str(sp))
    return s


def check_binding(plan_path: Path, plan: Plan, summary: dict, limits: RigLimits, model: PatientModel | None,
                  model_src: str | None, rig_src: str) -> None:
    """Refuse (BadInput, one line) a plan that is not the one planned for this model, ROM and rig."""
    sp = str(summary_path(plan_path))
    if samples_hash(plan) != summary["plan_samples_hash"]:
        raise BadInput(f"the plan's samples do not match plan_samples_hash of {Path(sp).name} "
                       "(the CSV was edited after planning): re-plan", file=str(plan_path))
    if summary["limits"] != limits.to_dict():
        diff = sorted(k for k in set(summary["limits"]) | set(limits.to_dict())
                      if summary["limits"].get(k) != limits.to_dict().get(k))
        raise BadInput(f"planned for other rig limits than {rig_src} ({', '.join(diff)} differ): re-plan for this rig",
                       file=sp, where="field limits")
    rom = summary["rom_deg"]
    try:
        df, pf, inv, ev = (float(rom[k]) for k in ("df", "pf", "inv", "ev"))
    except (KeyError, TypeError, ValueError):
        raise BadInput(f"expected df, pf, inv, ev in degrees, got {rom!r}", file=sp, where="field rom_deg") from None
    a, b = plan.alpha_deg, plan.beta_deg
    if model is None:
        lim_a, lim_b = max(df, pf), max(inv, ev)            # signs unknown: the wider side of each
        k = int(np.argmax(np.maximum(np.abs(a) - lim_a, np.abs(b) - lim_b)))
        if abs(a[k]) > lim_a + JOINT_TOL_DEG or abs(b[k]) > lim_b + JOINT_TOL_DEG:
            raise BadInput(f"joint angles alpha {a[k]:.2f}, beta {b[k]:.2f} deg at t = {plan.t[k]:.2f} s leave the "
                           f"summary's ROM {rom}", file=str(plan_path))
        return
    if summary["model_hash"] != model_hash(model):
        raise BadInput(f"planned for another model than {model_src} (model_hash {summary['model_hash'][:19]}... "
                       f"in {Path(sp).name}, {model_hash(model)[:19]}... here): plan for this patient",
                       file=str(plan_path))
    implied = GimbalMap(model).gimbal(plan.joint)[:, :2]
    err = np.abs(implied - plan.gimbal[:, :2])
    k, i = np.unravel_index(int(np.argmax(err)), err.shape)
    if err[k, i] > JOINT_TOL_DEG:
        name = ("psi_deg", "theta_deg")[i]
        raise BadInput(f"alpha_deg/beta_deg ({a[k]:.3f}, {b[k]:.3f}) disagree with {name} under {model_src}: "
                       f"{plan.gimbal[k, i]:.3f} deg in the CSV, {implied[k, i]:.3f} deg implied "
                       f"(tolerance {JOINT_TOL_DEG:g} deg)", file=str(plan_path), where=f"t = {plan.t[k]:.3f} s")
    s_df, s_inv = model.clinical_signs()
    clin_a, clin_b = s_df * a, s_inv * b
    over = np.column_stack([clin_a - df, -clin_a - pf, clin_b - inv, -clin_b - ev])
    k, i = np.unravel_index(int(np.argmax(over)), over.shape)
    if over[k, i] > JOINT_TOL_DEG:
        word, lim = (("DF", df), ("PF", pf), ("INV", inv), ("EV", ev))[i]
        raise BadInput(f"the joint angles reach {word} {lim + over[k, i]:.2f} deg at t = {plan.t[k]:.2f} s, beyond the "
                       f"summary's ROM {word} {lim:g} deg", file=str(plan_path))
    check_end_range(plan_path, plan, Rom(df, pf, inv, ev), model)


def check_end_range(plan_path: Path, plan: Plan, rom: Rom, model: PatientModel) -> None:
    """Refuse a plan that moves toward an end of ``rom`` faster than the planner's end-range speed
    allows (safety H56): the file is not trusted for it because it parsed."""
    ratio, k, j, v, left = END_RANGE.worst_step(plan.joint, plan.dt, rom.joint_limits_deg(model))
    if ratio > END_RANGE_TOL:
        sign = model.clinical_signs()[j] * (1 if v > 0 else -1)
        word = (("DF", "PF"), ("INV", "EV"))[j][0 if sign > 0 else 1]
        raise BadInput(f"the plan moves toward {word} at {abs(v):.1f} deg/s at t = {plan.t[k]:.2f} s with {left:.1f} deg "
                       f"left to the summary's ROM, faster than the {END_RANGE.cap_dps(left):.1f} deg/s allowed there "
                       "(slower toward the ROM's ends: planned by an older ankle-ocp?): re-plan", file=str(plan_path))


def run_envelope(model: PatientModel | None, summary: dict, side: str | None) -> Envelope:
    """The run's envelope: about the model's axes, or the population's when no model is known."""
    rom = Rom(*(float(summary["rom_deg"][k]) for k in ("df", "pf", "inv", "ev")))
    if model is not None:
        return ModelEnvelope(model, rom)
    return PopulationEnvelope(rom, side or "right")


def run(req: RunRequest, *, rig: Rig | None = None, comments: tuple[str, ...] = ()) -> RunResult:
    """Run ``req`` (see the module docstring); ``rig``: a rig the caller made instead of the
    request's; ``comments``: more run-log header lines. Bad input (exit 2) is refused before the rig
    is opened; a stop of the motion is the result's ``outcome``; Ctrl-C propagates."""
    ctl, spec = req.controls, req.rig
    v = req.tracking_limit_deg
    if not (math.isfinite(v) and v > 0):
        raise BadInput(f"expected a positive limit in degrees, got {v:g}", where="--tracking-limit-deg")
    if v > MAX_TRACKING_LIMIT_DEG:
        raise BadInput(f"{v:g} deg would switch the tracking check off; expected at most {MAX_TRACKING_LIMIT_DEG:g} deg",
                       where="--tracking-limit-deg")
    check_current_limit(req.current_limit_a)
    spec.check()
    limits = spec.limits()
    plan_path = standard_input(req.plan, "plan")
    log_text = default_output(None if req.log is None else str(req.log), [req.plan], "--log")
    plan = read_plan(plan_path, limits)
    log_path = output_path(log_text, req.force, "--log", default_name="run_log.csv", kind="run log",
                           inputs=[str(plan_path)] + ([req.model] if req.model else []))
    if log_path.resolve() == plan_path.resolve():
        raise BadInput("the log would overwrite the plan", file=str(log_path), where="--log")
    summary = read_summary(plan_path)
    model, model_src = find_model(plan_path, req.model)
    if model is not None:
        check_physical(model, model_src)
    elif req.patient is not None:
        raise BadInput(f"the plan's model was not found beside it: give --model MODEL.json, the model it was planned "
                       f"for (patient {req.patient.pid}'s record checks it): nothing was moved", file=str(plan_path))
    else:
        ctl.warning("warning: no model given or found (--model): the plan is not checked against the patient's "
                    "model, only its samples hash, rig limits and ROM; at run time the population envelope guards "
                    "the joints")
    guard = None
    if req.patient is not None:      # the record first: its ROM and its patient, whatever the summary says
        guard = with_record(req.patient, lambda rec: rec.guard_run(req.patient.pid, plan_path, model,
                                                                   model_named=req.model is not None))
    check_binding(plan_path, plan, summary, limits, model, model_src, spec.config or "the built-in limits")
    if model is not None:
        for warning in check_compatibility(model, side=spec.side, rig_id=spec.rig_id):
            ctl.warning(f"warning: {warning}")
    envelope = ModelEnvelope(model, guard.rom) if guard is not None else run_envelope(model, summary, spec.side)
    check_envelope(envelope, plan.psi_deg, plan.theta_deg, plan.t, str(plan_path), "plan t")
    head = [f"model {model_src}" if model_src else "model: none (no off-axis report)"]
    head += [c for c in (spec.sim_comment(" "),) if c] + list(comments)
    if guard is not None:
        head.append(f"patient: {req.patient.pid}; ROM {guard.rom.text()} deg (DF,PF,INV,EV) from the record")
    if spec.simulated and spec.side is None and model is not None:
        spec = replace(spec, side=model.side)     # the simulated foot is the plan's model's foot
    consistency = consistency_for(model, model_src)

    def recorded() -> Recorded | None:
        if guard is None or not log_path.exists():
            return None
        return register(req.patient, "the run", log_path.parent,
                        lambda rec: rec.register_run(req.patient.pid, guard.plan_id, log_path, model, guard.rom))

    outcome, report, message = Outcome.COMPLETED, None, None
    try:
        with connected(spec, "run", ctl.echo, rig) as r:
            try:
                report = run_plan(r, plan, limits, log_path, model=model, envelope=envelope, consistency=consistency,
                                  tracking_limit_deg=req.tracking_limit_deg, current_limit_a=req.current_limit_a,
                                  zero=False, comments=head, progress=ctl.progress, echo=ctl.echo,
                                  plan_source=str(plan_path), controls=ctl.stream)
            except RunAborted as exc:
                outcome, report, message = Outcome.STOPPED, exc.report, str(exc)
            except OperatorStop as exc:
                outcome, report = Outcome.OPERATOR, exc.partial
                message = stop_message(report)
    except KeyboardInterrupt:          # Ctrl-C or a signal, motors stopped: the log goes into the record first
        rec = recorded()
        if rec is not None:
            ctl.warning(rec.line())
        raise
    if model is None:
        ctl.say("no model given or recorded in the plan summary: off-axis report skipped (use --model)")
    rec = recorded()
    refined: tuple = (None, None, None)
    if guard is not None and outcome is Outcome.COMPLETED and rec is not None and rec.ok:
        refined = refine_after_run(req, guard.plan_id, log_path, model, ctl)
    return RunResult(req, outcome, report, log_path, plan_path, model_src, model_hash(model) if model else None,
                     samples_hash(plan), envelope.describe(), message, guard.rom if guard else None, rec, *refined)


def refine_after_run(req: RunRequest, plan_id: int, log_path: Path, model: PatientModel, ctl: Controls):
    """Every run refines the model: the run's log identified together with the sessions of its folder,
    judged against the model it ran with (``identification.refinement``), written as
    model_refined.json and registered in the record: the patient's next model when 'accepted', kept
    and flagged otherwise (the record's rule). Returns (identification, registration, error)."""
    folder = log_path.parent
    out = folder / FILES["model_refined"]
    try:
        sessions = SessionFolder(folder).session_files()
        res = identify(IdentifyRequest((*sessions, log_path), out, side=model.side, previous=model,
                                       patient_id=req.patient.pid, force=True, controls=ctl))
    except AnkleOcpError as exc:       # the run and its registration stand; say why there is no refinement
        return None, None, f"the run's data did not refine the model: {exc}"
    return res, register(req.patient, "the refinement", folder,
                         lambda rec: rec.register_refinement(req.patient.pid, plan_id, out)), None
