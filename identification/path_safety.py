"""Does an excitation pattern keep a foot inside its ROM, at the poses and along the path between them?

The rig is not back-drivable, so a pose, or a point of the jerk-limited move to it, that takes a
patient's joint past the ROM (or that no foot of theirs can follow: the closed chain has no
solution) would force the foot. Before any model exists the patient is anyone the prior allows,
so the checks here run over many patients at once (:func:`ankle_ocp.chain.solve_chains_batch`):

* :func:`joint_excess_deg` — per patient, the largest excursion beyond the ROM over a set of
  gimbal poses (inf where one is unreachable);
* :func:`tour_path` — the gimbal path a pattern is executed along (ruckig moves start → poses →
  neutral: the sweep of ``acquire --continuous``, or the stop-and-go route through each pose's
  pre-pose), densely sampled;
* :class:`PopulationSafety` and :func:`population_path_check` — the design's population rule:
  safe along the path for a fraction ``coverage`` (99.9 %) of a prior (the anatomy's in the first
  stage, the estimate's in the second), established on patients drawn afresh with a one-sided
  Clopper-Pearson upper bound on the fraction that is not.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp import kinematics as kin
from ankle_ocp.chain import solve_chains_batch
from ankle_ocp.encoders import outward_route
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import clinical_signs_of
from ankle_ocp.moves import rest_to_rest_path
from ankle_ocp.rom import Rom
from identification.fisher import DEFAULT_PRIOR, AxisPrior

#: at most this many rounds of :func:`pull_in_path`
PULL_IN_ROUNDS = 30
#: patient × pose pairs solved per batch (bounds the memory of the batched chain, ~0.3 GB)
BATCH_PAIRS = 400_000


def excess_matrix(axes_deg, poses_deg: np.ndarray, rom: Rom, side: str = "right",
                  min_conditioning: float = 0.0) -> np.ndarray:
    """(k, m): how far (deg) each patient (rows of ``axes_deg`` (k, 4), anatomical angles) is taken
    beyond the ROM at each rig-frame gimbal pose of ``poses_deg`` (m, 2), negative = inside by that
    much, inf = unreachable there (or closer than ``min_conditioning`` to the singularity). Each pose
    is solved on the closed chain's branch nearest neutral (the one a foot moved there from neutral
    is on, away from the singularity where the two merge)."""
    A = np.atleast_2d(np.asarray(axes_deg, float))
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    if side == "left":  # a left foot at (ψ, θ) is the mirror image of a right foot at (ψ, −θ)
        P = P * np.array([1.0, -1.0])
    r = np.radians(A)
    T = np.asarray(kin.axis_from_angles(r[:, 0], r[:, 1])).reshape(3, -1).T
    S = np.asarray(kin.axis_from_angles(r[:, 2], r[:, 3])).reshape(3, -1).T
    signs = clinical_signs_of(T, S)  # anatomical = rig frame for the right foot the poses were mirrored to
    out = np.empty((len(A), len(P)))
    step = max(1, BATCH_PAIRS // max(1, len(P)))
    for i in range(0, len(A), step):
        st, ok = solve_chains_batch(T[i:i + step], S[i:i + step], P[:, 0], P[:, 1], steps=1,
                                    min_conditioning=min_conditioning, yaw=False)
        df = signs[i:i + step, :1] * np.degrees(st[..., 0])
        inv = signs[i:i + step, 1:] * np.degrees(st[..., 1])
        ex = np.max(np.stack([df - rom.df, -df - rom.pf, inv - rom.inv, -inv - rom.ev]), axis=0)
        out[i:i + step] = np.where(ok, ex, math.inf)
    return out


def joint_excess_deg(axes_deg, poses_deg: np.ndarray, rom: Rom, side: str = "right",
                     min_conditioning: float = 0.0) -> np.ndarray:
    """Per patient (k,), the largest excursion (deg) beyond the ROM over the poses of
    :func:`excess_matrix`: 0 = inside everywhere, inf = some pose unreachable."""
    return np.maximum(excess_matrix(axes_deg, poses_deg, rom, side, min_conditioning).max(axis=1), 0.0)


@casadi_serial
def rom_excess_deg(axes_deg, poses_deg: np.ndarray, rom: Rom, side: str = "right") -> float:
    """Largest excursion (deg) beyond the ROM at ``poses_deg`` (rig frame) for a patient with these
    anatomical axes (0 = inside; inf = some pose unreachable: the rig would force the foot)."""
    return float(joint_excess_deg(np.asarray(axes_deg, float)[None], poses_deg, rom, side)[0])


@casadi_serial
def tour_path(poses_deg: np.ndarray, limits: RigLimits, start_deg=(0.0, 0.0), every: int = 5,
              approach: str = "sweep", legs: bool = False, mirrored: bool = False):
    """The gimbal path (N, 2) deg along which a pattern is executed: the jerk-limited moves
    start → poses → neutral (:func:`ankle_ocp.moves.rest_to_rest_path`), every ``every``-th control
    period, plus the points it stops at.

    ``approach``: ``sweep`` — straight through the poses (``acquire --continuous``); ``outward`` —
    ``hil.acquire``'s stop-and-go route (:func:`ankle_ocp.encoders.outward_route`: each pose's
    pre-pose, then the pose on the count grid); ``both`` — the two together. ``mirrored``: a left
    foot's poses in the right-foot frame (the route's count-0 rule mirrored with them).
    ``legs``: also return, per point, the index of the pose its move goes to (n: the return to neutral)."""
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    if approach == "both":
        parts = [tour_path(P, limits, start_deg, every, a, legs=True, mirrored=mirrored) for a in ("sweep", "outward")]
        path, leg = np.vstack([p for p, _ in parts]), np.concatenate([g for _, g in parts])
        return (path, leg) if legs else path
    if approach not in ("sweep", "outward"):
        raise ValueError(approach)
    per = 1 if approach == "sweep" else 2
    via = P if approach == "sweep" else outward_route(P, mirrored)
    _, path, tgt, _ = rest_to_rest_path(np.vstack([via, np.zeros((1, 2))]), limits, start_deg)
    path = np.vstack([path[::every], via])
    leg = np.concatenate([tgt[::every] // per, np.arange(len(via)) // per])
    return (path, leg) if legs else path


def pull_in_path(poses_deg: np.ndarray, limits: RigLimits, rom: Rom, patients: np.ndarray, start_deg=(0.0, 0.0),
                 every: int = 5, min_conditioning: float = 0.0, shrink: float = 0.04,
                 max_iter: int = PULL_IN_ROUNDS, mirrored: bool = False) -> tuple[np.ndarray, int]:
    """Move the poses whose moves take some patient beyond the ROM (or out of reach) towards neutral,
    ``shrink`` of their distance at a time, until the whole path (:func:`tour_path`, both routes) is
    inside for every patient in ``patients``. Both ends of an offending move are pulled in; the
    order is kept. Returns the poses and the number of rounds (``max_iter`` + 1: not achieved)."""
    P = np.asarray(poses_deg, float).reshape(-1, 2).copy()
    everyone = np.atleast_2d(np.asarray(patients, float))
    active = everyone  # after the first round only those within 2 deg of the ROM anywhere, until all pass
    for it in range(max_iter + 1):
        path, leg = tour_path(P, limits, start_deg, every, "both", legs=True, mirrored=mirrored)
        M = excess_matrix(active, path, rom, min_conditioning=min_conditioning)
        bad = M.max(axis=0) > 0
        if not bad.any() and active is not everyone:  # the others must pass too before it counts
            active = everyone
            M = excess_matrix(active, path, rom, min_conditioning=min_conditioning)
            bad = M.max(axis=0) > 0
        if not bad.any():
            return P, it
        if it == max_iter:
            break
        if active is everyone:
            active = everyone[M.max(axis=1) > -2.0]
        hit = np.unique(np.concatenate([leg[bad], leg[bad] - 1]))
        hit = hit[(hit >= 0) & (hit < len(P))]
        P[hit] *= 1.0 - shrink
    return P, max_iter + 1


def path_rom_excess_deg(poses_deg: np.ndarray, limits: RigLimits, rom: Rom, axes_pts, side: str = "right",
                        start_deg=(0.0, 0.0), every: int = 5, approach: str = "sweep",
                        min_conditioning: float = 0.0, mirrored: bool = False) -> float:
    """Largest excursion (deg) beyond the ROM along :func:`tour_path` for each patient axes in
    ``axes_pts`` (k, 4) or one (4,); inf if some point of it is unreachable (or closer than
    ``min_conditioning`` to the singularity)."""
    path = tour_path(poses_deg, limits, start_deg, every, approach, mirrored=mirrored)
    return float(joint_excess_deg(axes_pts, path, rom, side, min_conditioning).max())


def sample_patients(prior: AxisPrior, n: int, seed) -> np.ndarray:
    """``n`` patients' anatomical axis angles (n, 4) deg drawn from the (Gaussian) prior."""
    rng = np.random.default_rng(seed)
    return np.asarray(prior.mean_deg) + rng.standard_normal((n, 4)) * np.asarray(prior.sd_deg)


@casadi_serial
def population_rom_excess(poses_deg: np.ndarray, rom: Rom, prior: AxisPrior = DEFAULT_PRIOR, n: int = 1000,
                          seed: int = 0, side: str = "right") -> dict:
    """How far beyond the ROM the poses take a plausible population: ``n`` patients drawn from the
    (Gaussian) prior. Returns the fraction inside the ROM, the fraction that cannot reach some pose,
    and the median / 90th / 95th percentile of the per-patient excess (deg; inf if unreachable)."""
    ex = joint_excess_deg(sample_patients(prior, n, seed), poses_deg, rom, side)
    q = lambda p: float(np.quantile(ex, p, method="higher"))  # noqa: E731  (inf-safe order statistic)
    return {"inside": float(np.mean(ex <= 1e-6)), "unreachable": float(np.mean(~np.isfinite(ex))),
            "p50_deg": q(0.5), "p90_deg": q(0.9), "p95_deg": q(0.95), "n": n}


def upper_bound(failures: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper confidence bound on a fraction seen ``failures`` times in
    ``n`` draws (0 in n: 1 − (1 − c)^(1/n), ≈ 3/n at 95 %, the rule of three)."""
    from scipy.stats import beta  # local import: scipy.stats takes a while to load, only this bound needs it

    return 1.0 if failures >= n else float(beta.ppf(confidence, failures + 1, n - failures))


@dataclass(frozen=True)
class PopulationSafety:
    """The design's population safety rule: the pattern must keep the foot inside the ROM, and
    reachable, along its whole path for at least ``coverage`` of the prior (before any model exists
    the anatomy's; after a first estimate, the patients that estimate allows).

    The design imposes the ROM and reach at the poses and along the path on every one of
    ``design_patients`` patients drawn from ``prior``; the result is then checked on
    ``check_patients`` other patients, drawn afresh for each attempt, and accepted when the
    one-sided Clopper-Pearson upper bound (``confidence``) on the fraction that leaves the ROM or
    cannot follow the path is at most 1 − ``coverage`` (in 10,000 draws: at most 4 failures, bound
    0.092 %; none in 3,000 would do too, the rule of three). A failed check shrinks the ROM and
    the reach for the sampled patients a little and designs again. Deterministic by ``seed``: the
    design draws and each attempt's check draws are separate streams of it. ``population`` names
    the prior in messages and the pattern's header (the first stage's anatomy prior; the second
    stage's estimate, :func:`identification.sequential.estimate_safety`).
    """

    prior: AxisPrior = DEFAULT_PRIOR
    coverage: float = 0.999
    confidence: float = 0.95
    design_patients: int = 3000
    check_patients: int = 10000
    seed: int = 0
    every: int = 5             #: path sampled every this many control periods
    #: the sampled patients must reach every pose at least this far from the singularity where the
    #: chain's two branches merge (and the path 0.05 less); raised by 0.05 whenever fresh patients cannot follow
    min_conditioning: float = 0.05
    population: str = "the prior"

    def design_sample(self) -> np.ndarray:
        return sample_patients(self.prior, self.design_patients, [self.seed, 0])

    def check_sample(self, attempt: int) -> np.ndarray:
        return sample_patients(self.prior, self.check_patients, [self.seed, 1 + attempt])


def population_path_check(poses_deg: np.ndarray, limits: RigLimits, rom: Rom, patients: np.ndarray,
                          side: str = "right", start_deg=(0.0, 0.0), every: int = 5,
                          confidence: float = 0.95, mirrored: bool = False) -> dict:
    """The pattern's path (sweep and stop-and-go route, :func:`tour_path`) checked for every patient
    in ``patients`` (n, 4): the fraction inside the ROM and reaching every point, the number beyond
    the ROM and the number that cannot reach some point, the worst excursion of those that can (deg),
    the 99.9th percentile excursion, and the upper bound on the fraction that is not safe."""
    path = tour_path(poses_deg, limits, start_deg, every, "both", mirrored=mirrored)
    ex = joint_excess_deg(patients, path, rom, side)
    n = len(ex)
    unreachable = int(np.sum(~np.isfinite(ex)))
    beyond = int(np.sum(np.isfinite(ex) & (ex > 1e-6)))
    finite = ex[np.isfinite(ex)]
    return {"n": n, "inside": float((n - beyond - unreachable) / n), "beyond": beyond, "unreachable": unreachable,
            "worst_deg": float(finite.max()) if len(finite) else math.inf,
            "p999_deg": float(np.quantile(ex, 0.999, method="higher")),
            "upper_bound": upper_bound(beyond + unreachable, n, confidence), "confidence": confidence,
            "path_points": len(path)}
