"""Sequential design: after a first short acquisition, re-optimise the remaining poses for the estimate.

A one-shot design has to work for the whole prior population (:mod:`identification.design`):
poses that a strongly deviated subtalar axis cannot reach, or that would bend it past its range,
are excluded for everybody. After a first pass of a few seconds the patient's axes are known to
a fraction of a degree, so the rest of the time can be spent where *this* patient's axes are best
observed. :func:`redesign`:

1. turns the first estimate into a prior (:func:`prior_from_identification`: mean = estimate,
   sd = its standard deviations, inflated and floored so the design stays robust to the
   estimation error);
2. adds the information already collected (``F₀,k`` = Fisher information of the acquired poses
   for each prior point k) to the design objective, so the new poses complement the old ones;
3. re-runs the A-optimal design for the remaining time, starting from the last pose, with the
   population rule of the first stage (:class:`~identification.path_safety.PopulationSafety`) over
   the patients the estimate allows (:func:`estimate_safety`): the path inside the ROM and
   reachable for 99.9 % of them, shown on fresh draws, else no pattern.
"""
from __future__ import annotations

import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from identification.candidates import chain_states
from identification.design import Design, design, prior_set
from identification.fisher import (DEFAULT_PRIOR, AxisPrior, joint_information, marginal_information,
                                   rest_prior_information)
from identification.path_safety import PopulationSafety

#: the first estimate's sd is multiplied by this and floored at MIN_SD_DEG for the new prior
SD_INFLATION = 2.0
MIN_SD_DEG = 0.5


def _prior(mean_deg, sd_deg, inflation: float = SD_INFLATION, floor: float = MIN_SD_DEG) -> AxisPrior:
    sd = np.maximum(np.asarray(sd_deg, float) * inflation, floor)
    return AxisPrior(tuple(float(v) for v in mean_deg), tuple(float(v) for v in sd))


def prior_from_identification(ident, inflation: float = SD_INFLATION, floor: float = MIN_SD_DEG) -> AxisPrior:
    """Prior around an :class:`identification.fit.Identification` (right-foot rig frame)."""
    m = ident.model
    sd = np.degrees(np.sqrt(np.clip(np.diag(ident.cov_axes_rad2), 0, None)))
    return _prior((m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg), sd, inflation, floor)


def prior_from_model(model: PatientModel, inflation: float = SD_INFLATION, floor: float = MIN_SD_DEG) -> AxisPrior:
    """Prior around a saved model (uses ``covariance_axes_deg2`` if the file has it)."""
    cov = model.extra.get("covariance_axes_deg2")
    sd = np.sqrt(np.clip(np.diag(np.asarray(cov, float)), 0, None)) if cov is not None else np.full(4, 1.0)
    return _prior((model.theta_z_deg, model.theta_y_deg, model.phi_z_deg, model.phi_y_deg), sd, inflation, floor)


@casadi_serial
def estimate_population(prior: AxisPrior, anatomy: AxisPrior = DEFAULT_PRIOR) -> AxisPrior:
    """The patients an estimate allows: its prior (mean = estimate, inflated sd) times the anatomy
    prior the patient comes from, axis by axis (the Gaussian posterior of a tempered likelihood).
    After a short first stage one axis angle may be known worse than the anatomy knows it (φy: sd
    16° against 11°); the estimate's prior alone then puts a few % of its draws where no foot is,
    at the chain's singularity, unable to follow even a 1.5° move from neutral."""
    v, va = np.square(prior.sd_deg), np.square(anatomy.sd_deg)
    var = 1.0 / (1.0 / v + 1.0 / va)
    mean = var * (np.asarray(prior.mean_deg) / v + np.asarray(anatomy.mean_deg) / va)
    return AxisPrior(tuple(float(x) for x in mean), tuple(float(x) for x in np.sqrt(var)))


#: the sequential stage's population rule: patients sampled for the design, fresh ones for each check
#: (a design stream separate from the first stage's), see :class:`PopulationSafety`
ESTIMATE_DESIGN_PATIENTS = 3000
ESTIMATE_CHECK_PATIENTS = 10000
ESTIMATE_SEED = 1


def estimate_safety(prior: AxisPrior) -> PopulationSafety:
    """The first stage's population rule over the patients the estimate behind ``prior`` allows
    (:func:`estimate_population`)."""
    return PopulationSafety(prior=estimate_population(prior), design_patients=ESTIMATE_DESIGN_PATIENTS,
                            check_patients=ESTIMATE_CHECK_PATIENTS, seed=ESTIMATE_SEED,
                            population="the patients the estimate allows")


def acquired_information(prior: AxisPrior, done_poses_deg: np.ndarray, encoders: EncoderModel | None = None,
                         prior_kind: str = "cubature+mean") -> np.ndarray:
    """F₀ (k, p, p): information of the poses already measured, for each point of the prior set,
    about the shared unknowns of the *next* session (p = 4 axis angles; p = 6 with an edge-outward
    rest model). Each session has its own rest offsets δ (``identify FIRST.csv SECOND.csv`` fits a
    pair per acquisition: the coast differs between runs by more than its spread), so the first
    session's δ is marginalised here, F₀ = [[F₁, 0], [0, P_δ]] with F₁ its axes' information and
    P_δ the prior of the second session's δ, which the design marginalises at the end."""
    enc = encoders or EncoderModel.paper()
    pts, _ = prior_set(prior, prior_kind)
    P = rest_prior_information(enc)
    out = []
    done = np.asarray(done_poses_deg, float).reshape(-1, 2)
    for pt in pts:
        # a measured pose this prior point cannot reach says it is not the patient: it adds nothing there
        reach = chain_states(pt, done, min_conditioning=0.0)[1]
        G = (joint_information(pt, done[reach], enc) if reach.any() else 0.0) + P
        F = np.array(P, float)
        F[:4, :4] = marginal_information(G)
        out.append(F)
    return np.array(out)


def redesign(ident, done_poses_deg: np.ndarray, remaining_s: float, rom: Rom | None = None,
             limits: RigLimits | None = None, encoders: EncoderModel | None = None, *,
             prior_kind: str = "cubature+mean", **kw) -> Design:
    """Re-optimise the poses of the remaining ``remaining_s`` seconds for the current estimate ``ident``.

    ``done_poses_deg`` (m, 2): the gimbal poses already measured (in order; the new tour starts at
    the last one). Returns a :class:`~identification.design.Design` of the *new* poses only.
    """
    return redesign_for_prior(prior_from_identification(ident), done_poses_deg, remaining_s, rom, limits, encoders,
                              prior_kind=prior_kind, side=ident.model.side, **kw)


@casadi_serial
def redesign_for_prior(prior: AxisPrior, done_poses_deg: np.ndarray, remaining_s: float, rom: Rom | None = None,
                       limits: RigLimits | None = None, encoders: EncoderModel | None = None, *,
                       prior_kind: str = "cubature+mean", side: str = "right", start_deg=None,
                       safe: bool = True, **kw) -> Design:
    """:func:`redesign` for a prior around an estimate (e.g. :func:`prior_from_model`).

    ``done_poses_deg`` are rig-frame gimbal poses; for a left foot they are mirrored (θ → −θ) into
    the right-foot frame of the prior before their information is computed. ``safe``: the
    population rule of :func:`estimate_safety` (a ``safety=`` keyword replaces it), and the design
    made for the patients the estimate allows (:func:`estimate_population`, the rule's population:
    its points are the ones kept inside the ROM along the route and averaged over); False: the ROM
    and reach for the points of ``prior`` itself. A rule not met raises :class:`SolverFailure`.
    """
    done = np.asarray(done_poses_deg, float).reshape(-1, 2)
    done_r = done * np.array([1.0, -1.0]) if side == "left" else done
    kw.setdefault("safety", estimate_safety(prior) if safe else None)
    if safe:
        # after a short first stage the estimate's prior alone puts points where no foot is (φy ± 50°)
        prior = estimate_population(prior)
    F0 = acquired_information(prior, done_r, encoders, prior_kind) if len(done) else None
    if start_deg is None:
        start_deg = tuple(done[-1]) if len(done) else (0.0, 0.0)
    return design(rom, limits, remaining_s, encoders=encoders, prior=prior, prior_kind=prior_kind, F0=F0,
                  start_deg=tuple(start_deg), side=side, **kw)
