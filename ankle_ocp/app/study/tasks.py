"""The pure per-task functions of a study: one patient × one acquisition arm, on the digital twin.

Every arm is the product's pipeline (:mod:`ankle_ocp.app.pipeline`) on the twin of the patient's
ankle, on simulated time: the ``session`` arm is ``ankle-ocp session`` itself (the population-safe
first design, then stages while they pay, each acquisition inside its envelope, each later design
with its rule, the joint fit), the ``two-stage`` arm ``ankle-ocp session --two-stage``, the others
one acquisition of their pattern (the ``one-shot`` and ``continuous`` arms the pattern of
``ankle-ocp design --one-shot``) and its identification. A task's result depends only
on its arguments (the frozen :class:`~.spec.Study`, the patient index and the arm's name): every
random draw comes from a generator seeded by (study seed, patient, arm), the twin runs on its
simulated clock, and wall-clock times go to ``meta``, not into the row. So a row is the same
whichever worker computes it and in which order. What is expensive and shared (the designed
patterns of a given ROM and budget; the planner's and identification's CasADi solvers, cached in
their own modules) is built once per worker process, on first use.
"""
from __future__ import annotations

import math
import tempfile
import time
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ankle_ocp.app.pipeline import (AcquireRequest, DesignRequest, IdentifyRequest, RigSpec, SessionRequest, acquire,
                                    design, identify, session)
from ankle_ocp.app.pipeline.sessions import folder_path
from ankle_ocp.app.study.engine import one_line
from ankle_ocp.app.study.spec import Arm, Study
from ankle_ocp.errors import AnkleOcpError
from ankle_ocp.formats.pattern import paper_pattern, parse_pattern
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from ankle_ocp.rom import Rom
from hil.executor import RunAborted, run_plan
from hil.sim_rig import SimRig
from identification.fisher import DEFAULT_PRIOR
from identification.path_safety import rom_excess_deg
from trajectories.planner import plan_protocol

#: gimbal step (deg) of the paper's encoders: the pattern shift is drawn in counts
GIMBAL_STEP_DEG = 0.25
#: every how many plan samples the planned path is checked against the true ROM (20 ms at 1 kHz)
PLAN_ROM_EVERY = 20


@dataclass(frozen=True)
class Patient:
    index: int
    axes_deg: tuple[float, float, float, float]
    side: str
    rom: Rom
    rig_seed: int | None
    backlash_deg: float


def _rng(study: Study, *key: int) -> np.random.Generator:
    return np.random.default_rng([study.seed, *key])


def draw_patient(study: Study, index: int) -> Patient:
    """Patient ``index`` of the study: axes from the prior, side, ROM (rounded to whole degrees, as
    measured in a clinic) and the twin's unit-to-unit spread; the same in every arm."""
    rng = _rng(study, index, 0)
    if study.prior == "anatomical":
        axes = np.asarray(DEFAULT_PRIOR.mean_deg) + rng.standard_normal(4) * np.asarray(DEFAULT_PRIOR.sd_deg)
    else:
        axes = np.asarray(study.axes_deg) + rng.uniform(-study.jitter_deg, study.jitter_deg, 4)
    side = "left" if rng.uniform() < study.left_fraction else "right"
    rom = np.round(np.clip(np.asarray(study.rom_deg) + rng.standard_normal(4) * np.asarray(study.rom_sd_deg), 5, 90))
    lo, hi = study.backlash_deg
    backlash = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
    rig_seed = int(rng.integers(2 ** 31)) if study.friction_spread else None
    return Patient(index, tuple(float(a) for a in axes), side, Rom(*(float(r) for r in rom)), rig_seed, backlash)


@lru_cache(maxsize=64)
def designed_poses(rom: Rom, budget_s: float, rom_on: str, side: str) -> np.ndarray:
    """``ankle-ocp design --one-shot``'s pattern for this ROM and budget: built once per worker."""
    d = design(DesignRequest(rom=rom, duration_s=budget_s, one_shot=True, rom_on=rom_on, side=side)).design
    d.poses_deg.setflags(write=False)
    return d.poses_deg


@lru_cache(maxsize=64)
def first_pattern(rom: Rom, budget_s: float, first_s: float, side: str) -> str:
    """The session's first pattern (pattern_first.csv) for this ROM, budget and foot, as its text:
    designed once per worker, then given to each patient's session, which uses it (``resume``) as
    it would had it designed it itself (the design is deterministic)."""
    with tempfile.TemporaryDirectory(prefix="ankle-ocp-study-") as d:
        out = Path(d) / "pattern_first.csv"
        design(DesignRequest(out, rom=rom, duration_s=budget_s, first_s=first_s, side=side))
        return out.read_text()


class ArmStopped(AnkleOcpError):
    """A patient's session stopped (its row's error)."""


def twin(p: Patient, state_dir: str) -> RigSpec:
    """The patient's twin as the pipeline opens it: the hidden foot, its rig's friction drawn from
    the patient's seed, simulated time, homed at its true neutral in each connection."""
    return RigSpec("sim", p.axes_deg, p.side, p.backlash_deg, sim_fast=True, sim_seed=p.rig_seed, state_dir=state_dir,
                   rig_id="sim", home_first=lambda text: True)


def _rig(p: Patient) -> SimRig:
    return SimRig(sim_axes=p.axes_deg, backlash_deg=p.backlash_deg, seed=p.rig_seed, realtime=False, side=p.side)


def _shifted(poses: np.ndarray, rng: np.random.Generator, shift_counts: float) -> np.ndarray:
    """The pattern shifted as a whole by up to ± ``shift_counts`` gimbal counts (where the commands fall
    inside the encoder cells then differs from patient to patient, as a designed pattern's poses do)."""
    return np.asarray(poses, float) + rng.uniform(-shift_counts, shift_counts, 2) * GIMBAL_STEP_DEG


def _errors(ident, p: Patient) -> dict:
    truth = PatientModel(*p.axes_deg)
    m = ident.model
    fit = m.extra.get("fit") or {}
    out = {"n_samples": int(ident.n_samples),
           "chi2_dof": float(fit.get("residual_variance_ratio", math.nan))}
    for k, axis, true in (("ttj", m.ttj_axis(), truth.ttj_axis()), ("stj", m.stj_axis(), truth.stj_axis())):
        err = axis_angle_between_deg(axis, true)
        out[f"{k}_err_deg"] = float(err)
        out[f"{k}_sd_deg"] = float(ident.sd_deg[k])
        out[f"{k}_ci95_deg"] = float(ident.ci95_deg[k])
        out[f"{k}_inside_cone"] = bool(err <= ident.ci95_deg[k])
    out["identified_axes_deg"] = ";".join(repr(float(v)) for v in (m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg))
    return out


def _session_arm(study: Study, arm: Arm, p: Patient, work: Path):
    """The ``session`` arm (``ankle-ocp session``) or the ``two-stage`` arm (``--two-stage``) on the patient's
    twin: the first pattern, the same for every patient of a ROM, from this worker's cache."""
    folder = work / "session"
    folder.mkdir()
    folder_path(folder, "pattern_first").write_text(first_pattern(p.rom, study.budget_s, arm.first_s, p.side))
    res = session(SessionRequest(folder, twin(p, str(work / "state")), p.rom, study.budget_s, arm.first_s,
                                 resume=True, staged=arm.pattern == "session"))
    if res.stop is not None:
        raise ArmStopped(f"the session stopped at stage {res.stop.index} ({res.stop.stage.title}): {res.stop.reason}")
    acq = res.acquisitions
    poses = np.vstack([np.column_stack([a.session.psi_deg, a.session.theta_deg]) for a in acq])
    stopped = next((a.session.header.stopped for a in acq if a.session.header.stopped), None)
    return res.identification, poses, sum(a.duration_s for a in acq), stopped


def _acquire_arm(study: Study, arm: Arm, p: Patient, rng: np.random.Generator, work: Path):
    """Acquire and identify one arm; returns (identification, rig-frame poses acquired, acquisition s, notes)."""
    if arm.pattern in ("session", "two-stage"):
        return _session_arm(study, arm, p, work)
    if arm.pattern in ("one-shot", "continuous"):
        poses = designed_poses(p.rom, study.budget_s, arm.rom_on, p.side)
    elif arm.pattern == "paper":
        poses = paper_pattern()
    else:
        poses = parse_pattern(arm.pattern)
    # the whole pattern shifted (where its commands fall in the encoder cells differs from patient to patient)
    cont = arm.pattern == "continuous"
    a = acquire(AcquireRequest(twin(p, str(work / "state")), None, _shifted(poses, rng, study.shift_counts),
                               envelope=False, continuous=cont, duration_s=study.budget_s if cont else None))
    if a.message is not None:
        raise RunAborted(a.message)
    s = a.session
    ident = identify(IdentifyRequest((s,), side=p.side, write=False)).identification
    return ident, np.column_stack([s.psi_deg, s.theta_deg]), a.duration_s, s.header.stopped


def _therapy(study: Study, p: Patient, model: PatientModel) -> dict:
    """Plan the study's protocol for the identified model and run it on the twin of the true ankle."""
    limits = RigLimits()
    out: dict = {}
    plan = plan_protocol(model, study.protocol, limits)
    out["plan_s"] = float(plan.duration)
    out["plan_rom_excess_deg"] = rom_excess_deg(p.axes_deg, plan.gimbal[::PLAN_ROM_EVERY, :2], p.rom, p.side)
    try:
        report = run_plan(_rig(p), plan, limits, None, model=model, echo=None)
    except RunAborted as exc:
        report = exc.report
        out["run_stop"] = str(exc)
    if report is not None:
        out.update(run_completed=bool(report.completed), rms_tracking_deg=float(report.rms_tracking_deg),
                   peak_tracking_deg=float(report.peak_tracking_deg))
        if report.stop_reason and "run_stop" not in out:
            out["run_stop"] = str(report.stop_reason)
    return out


def task_key(study: Study, patient: int, arm: str) -> str:
    """The row's key: (patient, arm, seed) of this study (its fingerprint keeps studies apart)."""
    return f"study-{study.fingerprint()}-p{patient:06d}-{arm}-s{study.seed}"


def run_task(study: Study, patient: int, arm_name: str) -> dict:
    """One patient × arm: acquire on the twin, identify, compare with the truth, optionally plan and
    run the therapy. Returns ``{"key", "row", "meta"}``; a failure is a row with ``error`` set."""
    t0 = time.perf_counter()
    arm = next(a for a in study.arms if a.name == arm_name)
    p = draw_patient(study, patient)
    row: dict = {"patient": patient, "arm": arm_name, "seed": study.seed, "pattern": arm.pattern, "side": p.side,
                 "true_axes_deg": ";".join(f"{v:.4f}" for v in p.axes_deg),
                 "rom_deg": ";".join(f"{v:g}" for v in (p.rom.df, p.rom.pf, p.rom.inv, p.rom.ev)),
                 "rig_seed": p.rig_seed, "backlash_deg": p.backlash_deg, "error": ""}
    try:
        with tempfile.TemporaryDirectory(prefix="ankle-ocp-study-") as work:
            ident, poses, acq_s, stopped = _acquire_arm(study, arm, p, _rng(study, patient, 1,
                                                                           zlib.crc32(arm_name.encode())), Path(work))
        row.update(acq_s=float(acq_s), acq_stopped=stopped or "", n_poses=int(len(poses)),
                   acq_rom_excess_deg=rom_excess_deg(p.axes_deg, poses, p.rom, p.side), **_errors(ident, p))
        if study.protocol is not None and arm_name in study.protocol_arms:
            row.update(_therapy(study, p, ident.model))
    except Exception as exc:  # noqa: BLE001  (a failed patient is a row of the table, never the end of the study)
        row["error"] = one_line(f"{type(exc).__name__}: {exc}")
    return {"key": task_key(study, patient, arm_name), "row": row, "meta": {"task_s": time.perf_counter() - t0}}


def study_jobs(study: Study) -> list[tuple[str, tuple]]:
    """Every (key, args of :func:`run_task`) of the study, patient-major."""
    return [(task_key(study, i, a.name), (study, i, a.name)) for i in range(study.patients) for a in study.arms]
