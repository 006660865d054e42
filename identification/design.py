"""Optimal excitation design: which gimbal poses, in which order, identify a patient's axes best.

The acquisition is stop-and-go: the rig moves (ruckig, jerk-limited, rest to rest) to each pose,
settles, and records one sample (ψ, θ, φ). For a time budget T the design chooses the poses
``(ψ_i, θ_i)`` that minimise the *expected* Cramér-Rao bound of the two axis directions over a
prior population of patients (:class:`identification.fisher.AxisPrior`, Isman & Inman 1969,
Inman 1976), i.e. an A-optimal Bayesian design::

    min_{ψ,θ}  Σ_k w_k · (sd_T,k² + sd_S,k²)        sd² from F_k⁻¹,  F_k = F₀,k + Σ_i F(axes_k, pose_i)

The pieces, one job each: the candidate grid and the greedy selection
(:mod:`identification.candidates`), the Ipopt refinement (:mod:`identification.pose_nlp`), the
tour and its times (:mod:`identification.tour`), the ROM checks over the poses and the path
(:mod:`identification.path_safety`) and the options (:mod:`identification.design_options`).
:func:`design` puts them together. Constraints:

* patient ROM on the joint angles, −PF ≤ DF ≤ DF, −EV ≤ INV ≤ INV (clinical signs from
  :meth:`PatientModel.clinical_signs`). ``rom_on="all"`` (default): for *every* point of the prior
  set (the mean and the cubature points at mean ± 2σ along each axis); ``"nominal"``: the mean only;
* the ROM along the path between the poses too: ruckig's time-synchronised moves are curved in
  (ψ, θ), and the closed chain bends them further in the joint angles, so between two poses on the
  ROM boundary the foot can go past it. :func:`design` checks the whole path, sweep and stop-and-go
  route, every 50 ms, and designs again with the ROM shrunk by the excess until it is within
  :data:`~identification.design_options.PATH_ROM_TOL_DEG` (``info.path_attempts``);
* with a :class:`~identification.path_safety.PopulationSafety` rule (the first stage over the
  anatomy prior, the sequential stage over the patients its estimate allows): the poses and the
  path inside the ROM, and reachable, for every one of its sampled patients, and then for at
  least 99.9 % of its prior as established on patients drawn afresh (Clopper-Pearson); a check
  that fails pulls the poses in and designs again, and a rule not met refuses the design;
* the rig's gimbal range (RIG.toml) on ψ, θ, less a margin; every pose reachable by every prior
  point; a minimum spacing between poses (default 1.5°, six gimbal counts), so every sample
  follows a real move.

The number of poses is chosen so the stop-and-go tour fits the budget. The bound is that of the
measurement model ``encoders`` (:mod:`identification.fisher`): uniform quantisation, or for
``hil.acquire``'s default outward approach the ``edge-outward`` rest model, whose per-gimbal rest
offsets δ are marginalised.

With the population prior a one-shot design is conservative (a broad prior leaves little room
inside everybody's ROM), so the default workflow of ``ankle-ocp design`` is two-stage: a short
safe first pattern, then :mod:`identification.sequential` re-optimises the rest for the
patient's estimate, whose prior is narrow. The poses and arrival times are written by
:func:`ankle_ocp.formats.pattern.write_pattern_csv` as the file ``acquire --pattern`` reads.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp.chain import ChainError, solve_path
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.errors import BadInput, Degenerate, SolverFailure
from ankle_ocp.limits import RigLimits
from ankle_ocp.moves import move_duration
from ankle_ocp.rom import Rom
from identification.candidates import candidate_poses, chain_of, greedy_select
from identification.design_options import (PATH_ROM_ATTEMPTS, PATH_ROM_TOL_DEG, SAFETY_ATTEMPTS,
                                          SAFETY_MARGIN_STEP_DEG, DesignOptions)
from identification.fisher import AxisPrior, axis_variances, joint_information, rest_prior_information
from identification.path_safety import (PULL_IN_ROUNDS, PopulationSafety, excess_matrix, path_rom_excess_deg,
                                       population_path_check, pull_in_path)
from identification.pose_nlp import optimise_poses
from identification.tour import order_tour, schedule


@dataclass
class SafetyResult:
    """What the population rule (:class:`~identification.path_safety.PopulationSafety`) found."""

    established: bool                     #: the path safe for ``coverage`` of ``population``, shown on fresh patients
    coverage: float
    design_patients: int
    seed: int
    min_conditioning: float
    population: str
    prior_mean_deg: list[float]
    prior_sd_deg: list[float]
    check: dict | None                    #: the last check (:func:`~identification.path_safety.population_path_check`)


@dataclass
class DesignInfo:
    """How a design was made: the solver, the prior set, the ROM criterion and what it took to keep
    the path inside the ROM (and, with a population rule, its result)."""

    status: str                           #: greedy, or the refinement's Ipopt status
    tried: list[dict]                     #: every greedy and Ipopt attempt of the last design
    n_candidates: int
    prior_points: list                    #: the prior set the bound is averaged over (right-foot frame)
    prior_weights: list
    settle_s: float
    min_spacing_deg: float
    rom_deg: list[float]
    rom_on: str
    side: str
    rest: str                             #: the measurement model's rest model
    rest_spread_counts: float | None
    pull_in_rounds: int | None            #: rounds of the path pull-in (with guarded patients)
    solve_time_s: float
    rom_margin_deg: float = 0.0           #: how far the poses were pulled inside the ROM for the path
    path_rom_excess_deg: float = math.nan  #: beyond the ROM along the path (inf: a point cannot follow it)
    path_attempts: list[dict] = field(default_factory=list)
    population_safety: SafetyResult | None = None


@dataclass
class Design:
    poses_deg: np.ndarray                 # (n, 2) in visiting order
    arrival_s: np.ndarray                 # planned arrival time at each pose
    total_s: float                        # including the return to neutral
    expected_sd_deg: dict[str, float]     # prior-averaged bound (root mean variance)
    nominal_sd_deg: dict[str, float]      # bound for the prior's nominal axes
    joint_range_deg: dict[str, tuple[float, float]]  # nominal α, β reached
    info: DesignInfo


def _evaluate(poses: np.ndarray, prior_pts: np.ndarray, w: np.ndarray, enc: EncoderModel,
              F0: np.ndarray | None = None, axis_weights: tuple[float, float] = (1.0, 1.0)) -> tuple[dict, dict, float]:
    """(prior-RMS bound, nominal bound, design objective in deg²) of the poses (δ marginalised)."""
    vt = vs = 0.0
    nom = None
    for j, (ax, wj) in enumerate(zip(prior_pts, w)):
        F = joint_information(ax, poses, enc) + (F0[j] if F0 is not None else rest_prior_information(enc))
        C = np.linalg.inv(F)
        t2, s2 = axis_variances(C, np.radians(ax))
        if j == 0:
            nom = {"ttj": math.degrees(math.sqrt(t2)) if t2 > 0 else math.inf,
                   "stj": math.degrees(math.sqrt(s2)) if s2 > 0 else math.inf}
        vt += wj * t2
        vs += wj * s2
    ws = float(np.sum(w))
    obj = math.degrees(math.degrees(axis_weights[0] * vt + axis_weights[1] * vs))
    if not (vt > 0 and vs > 0):  # the information is (numerically) singular: these poses do not determine the axes
        return {"ttj": math.inf, "stj": math.inf}, nom, math.inf
    return {"ttj": math.degrees(math.sqrt(vt / ws)), "stj": math.degrees(math.sqrt(vs / ws))}, nom, obj


def prior_set(prior: AxisPrior, kind: str) -> tuple[np.ndarray, np.ndarray]:
    pts, w = prior.points(kind)
    if kind == "cubature":  # the nominal must be in the set (ROM constraint), with weight 0
        pts = np.vstack([np.asarray(prior.mean_deg, float), pts])
        w = np.concatenate([[0.0], w])
    return pts, w


@casadi_serial
def design(rom: Rom | None = None, limits: RigLimits | None = None, duration_s: float = 60.0,
           options: DesignOptions | None = None, *, progress=None, **overrides) -> Design:
    """Choose and order the poses of a stop-and-go acquisition that fits ``duration_s``.

    ``options`` (:class:`~identification.design_options.DesignOptions`), with any of its fields
    given as keywords overriding it:

    ``encoders``: the measurement model the bound assumes (default the paper's encoders with
    uniform quantisation; ``ankle-ocp design`` defaults to the ``edge-outward`` rest model of
    ``hil.acquire``'s outward approach, whose per-gimbal rest offsets δ are marginalised).

    ``F0`` (k, p, p): information already gathered about the shared unknowns (p = 4 axis angles,
    6 with the rest offsets δ, including their prior once: :func:`identification.sequential.
    acquired_information`), per prior point (sequential design), for the prior in the right-foot
    frame (for ``side="left"``: of the mirrored poses, see below).

    Safety: ``rom_on="all"`` (default) keeps every pose inside the ROM for every point of the prior
    set; ``"nominal"`` for the prior's mean only. ``safety`` (a
    :class:`~identification.path_safety.PopulationSafety`) adds the first stage's rule: the path
    inside the ROM and reachable for at least its ``coverage`` of its prior, established with a
    confidence bound (``info.population_safety``), else :class:`SolverFailure`. Every pose is
    always reachable (a closed-chain solution exists) for every prior point; without ``safety`` (a
    sequential design with ``safe=False``) so is the whole path: when a prior point cannot follow
    it, the poses are kept further from the edge of reach and the moves pulled in, design after
    design, else :class:`SolverFailure`.

    ``side="left"``: the prior and ROM stay in the right-foot anatomical frame; a left foot at rig
    pose (ψ, θ) is the mirror image (Z → −Z) of a right foot at (ψ, −θ) with the same anatomical
    axes, so the design is made for the right foot with the θ range mirrored and its θ negated.
    ``progress(text)``: called at the start of each step (for a progress display).
    """
    o = replace(options or DesignOptions(), **overrides)
    if o.side not in ("right", "left"):
        raise BadInput(f"side must be right or left, got {o.side!r}", where="--side")
    if o.rom_on not in ("all", "nominal"):
        raise ValueError(o.rom_on)
    rom = rom or Rom()
    limits = limits or RigLimits()
    if o.side == "left":
        (p_lo, p_hi), (t_lo, t_hi) = limits.range_deg
        d = design(rom, replace(limits, range_deg=((p_lo, p_hi), (-t_hi, -t_lo))), duration_s,
                   replace(o, side="right", mirrored=True, start_deg=(o.start_deg[0], -o.start_deg[1])),
                   progress=progress)
        d.poses_deg = d.poses_deg * np.array([1.0, -1.0])
        d.info.side = "left"
        return d
    say = progress or (lambda text: None)
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise BadInput(f"expected a positive duration in seconds, got {duration_s:g}", where="--duration-s")
    if not (math.isfinite(o.settle_s) and o.settle_s >= 0):
        raise BadInput(f"expected a settle time >= 0 s, got {o.settle_s:g}", where="--settle-s")
    t_start = time.perf_counter()
    pts, w = prior_set(o.prior, o.prior_kind)
    # the ROM is imposed at the poses; the jerk-limited path between two poses on the ROM boundary
    # can bulge beyond it, and the device is not back-drivable: pull every pose in by the excess
    # found and design again until the path is inside too (for every prior point the ROM is
    # imposed on, and every patient of the safety rule's sample)
    safe = o.safety.design_sample() if o.safety is not None else None
    if safe is not None:  # a path that starts beyond the ROM cannot be pulled inside: say so at once
        out = int(np.sum(excess_matrix(safe, np.array([o.start_deg]), rom).max(axis=1) > 0.0))
        if out:
            raise SolverFailure(f"the tour starts at ({o.start_deg[0]:.2f}, {o.start_deg[1]:.2f}) deg, beyond the ROM "
                                f"or out of reach for {out} of {len(safe)} patients sampled from "
                                f"{o.safety.population}: no path from there is safe for them; start from neutral")
    path_pts = pts if o.rom_on == "all" else pts[:1]
    tol = PATH_ROM_TOL_DEG if safe is None else 0.0  # the safety rule asks for inside, not nearly inside
    margin, cond, attempts, check = o.rom_margin_deg, (o.safety.min_conditioning if o.safety else 0.0), [], None
    # without a safety rule (a sequential design with safe=False) the prior points are guarded the same way once
    # one of them cannot follow the path: poses reachable with a growing conditioning, offending moves pulled in
    guard = safe
    for attempt in range(PATH_ROM_ATTEMPTS if safe is None else SAFETY_ATTEMPTS):
        d = _design_at_margin(rom, limits, duration_s, o, pts, w, margin, guard, cond, say)
        # the prior points at every control period: the run-time envelope checks each setpoint the rig is sent
        excess = path_rom_excess_deg(d.poses_deg, limits, rom, path_pts, start_deg=o.start_deg, every=1, approach="both",
                                     mirrored=o.mirrored)
        if safe is not None and d.info.pull_in_rounds > PULL_IN_ROUNDS:  # else the pull-in showed it inside
            excess = max(excess, path_rom_excess_deg(d.poses_deg, limits, rom, safe, start_deg=o.start_deg,
                                                     every=o.safety.every, approach="both", mirrored=o.mirrored,
                                                     min_conditioning=max(0.0, cond - 0.05)))
        attempts.append({"rom_margin_deg": round(margin, 3), "path_excess_deg": round(excess, 3),
                         "n": len(d.poses_deg), **({"min_conditioning": round(cond, 3)} if guard is not None else {})})
        if not math.isfinite(excess):
            guard = path_pts if guard is None else guard
            cond += 0.05  # some patient cannot follow the path: keep the poses further from that edge
            say(f"path not reachable for every {'sampled patient' if safe is not None else 'prior point'}: "
                f"conditioning {cond:.2f}")
            continue
        if excess > tol:
            margin += excess + PATH_ROM_TOL_DEG
            say(f"path {excess:.2f} deg beyond the ROM between poses: ROM margin {margin:.2f} deg")
            continue
        if o.safety is None:
            break
        say(f"checking the path on {o.safety.check_patients} fresh patients")
        check = population_path_check(d.poses_deg, limits, rom, o.safety.check_sample(attempt),
                                      start_deg=o.start_deg, every=o.safety.every, confidence=o.safety.confidence,
                                      mirrored=o.mirrored)
        attempts[-1]["check"] = {k: check[k] for k in ("n", "beyond", "unreachable", "worst_deg", "upper_bound")}
        if check["upper_bound"] <= 1.0 - o.safety.coverage:
            break
        # a little further inside the ROM if fresh patients left it, further from the edge of reach if
        # some could not follow, and design again (small steps: each one costs information)
        if check["beyond"]:
            margin += SAFETY_MARGIN_STEP_DEG
        if check["unreachable"]:
            cond += 0.05
        say(f"{check['beyond']} of {check['n']} fresh patients beyond the ROM, {check['unreachable']} cannot follow: "
            f"ROM margin {margin:.2f} deg, conditioning {cond:.2f}")
    d.info = replace(d.info, solve_time_s=time.perf_counter() - t_start, rom_margin_deg=attempts[-1]["rom_margin_deg"],
                     path_rom_excess_deg=excess, path_attempts=attempts)
    if o.safety is not None:
        d.info.population_safety = SafetyResult(
            established=check is not None and check["upper_bound"] <= 1.0 - o.safety.coverage,
            coverage=o.safety.coverage, design_patients=o.safety.design_patients, seed=o.safety.seed,
            min_conditioning=cond, population=o.safety.population, prior_mean_deg=list(o.safety.prior.mean_deg),
            prior_sd_deg=list(o.safety.prior.sd_deg),
            check=check)
        if not d.info.population_safety.established:  # never hand out a pattern the rule did not accept
            last = (f"last check: {check['beyond']} of {check['n']} fresh patients beyond the ROM, "
                    f"{check['unreachable']} cannot follow, unsafe at most {100 * check['upper_bound']:.3f} %"
                    if check is not None else f"no design inside the ROM, path excess {excess:.2f} deg")
            raise SolverFailure(f"no {duration_s:g} s pattern was shown safe for {100 * o.safety.coverage:g} % of "
                                f"{o.safety.population} within {len(attempts)} designs ({last}); nothing written")
    elif not math.isfinite(excess):  # never hand out a path that a patient the estimate allows cannot follow
        raise SolverFailure(f"no {duration_s:g} s pattern whose path every point of the estimate's prior can follow "
                            f"({len(path_pts)} points) within {len(attempts)} designs, the poses kept up to "
                            f"conditioning {cond:.2f} from the edge of reach; nothing written: a longer first stage "
                            "narrows the estimate")
    return d


def _design_at_margin(rom: Rom, limits: RigLimits, duration_s: float, o: DesignOptions, pts: np.ndarray,
                      w: np.ndarray, rom_margin_deg: float, safe: np.ndarray | None, cond: float, say) -> Design:
    """:func:`design` for a right foot with the ROM shrunk by ``rom_margin_deg`` at the poses (also for
    every patient of ``safe`` (s, 4), when given, each reaching every pose with conditioning ``cond`` and
    the moves between them pulled in until each follows them inside the ROM: the safety rule's sample,
    or, without a rule, a sequential design's prior points)."""
    enc = replace(o.encoders or EncoderModel.paper(), mirrored=o.mirrored)
    settle_s, min_spacing_deg, range_margin_deg, refine = o.settle_s, o.min_spacing_deg, o.range_margin_deg, o.refine
    F0, start_deg, max_poses, axis_weights, rom_on = o.F0, o.start_deg, o.max_poses, o.axis_weights, o.rom_on
    t_start = time.perf_counter()
    say("candidate poses")
    cand, cstates = candidate_poses(pts, rom, limits, step_deg=min(1.5, max(min_spacing_deg, 0.5)),
                                    range_margin_deg=range_margin_deg, rom_margin_deg=rom_margin_deg,
                                    rom_on=rom_on)
    who = "the sampled population" if o.safety is not None else "every point of the estimate's prior"
    if safe is not None:  # inside the ROM (shrunk by the margin) and reachable for every guarded patient
        keep = _safe_for(safe, cand, rom, rom_margin_deg, cond)
        if not keep.any():
            raise SolverFailure(f"no gimbal pose is inside the ROM for {who} (and reachable for it with "
                                f"conditioning {cond:.2f}): the ROM is too small for a design safe for it")
        cand, cstates = cand[keep], cstates[:, keep]
    # how many poses fit: size with the (fast) greedy design, then refine that many with Ipopt
    say("greedy design and tour")
    typical = move_duration((0, 0), (3 * max(min_spacing_deg, 1.0), 0), limits, whole_periods=True) + settle_s
    n = int(max(4, min(max_poses, duration_s // typical)))
    tried = []
    fits: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for _ in range(20):
        sel = greedy_select(cand, cstates, pts, w, n, enc, F0, min_spacing_deg, axis_weights)
        n_sel = len(sel)  # the feasible region may not hold n poses at this spacing
        poses = cand[sel][order_tour(cand[sel], limits, start_deg)]
        total = schedule(poses, limits, settle_s, start_deg, mirrored=o.mirrored)[1]
        tried.append({"n": n_sel, "total_s": round(total, 3), "stage": "greedy"})
        if total <= duration_s + 1e-9:
            fits[n_sel] = (sel, poses)
            if n_sel < n or (n_sel + 1) in [t["n"] for t in tried if t["total_s"] > duration_s] or n_sel >= max_poses:
                break
            per = total / n_sel
            n = min(max_poses, n_sel + max(1, int((duration_s - total) // per)))
        else:
            if n_sel <= 4:
                break
            per = total / n_sel
            n = max(4, n_sel - max(1, int(math.ceil((total - duration_s) / per))))
            if n in fits:
                break
    if not fits:
        raise BadInput(f"not even 4 poses fit in {duration_s:g} s with a settle time of {settle_s:g} s "
                       f"(tried {tried})", where="--duration-s")
    n = max(fits)
    sel, poses = fits[n]
    status = "greedy"
    if refine:
        say(f"Ipopt refinement of {n} poses")
        opt = optimise_poses(cand[sel], cstates[:, sel], pts, w, rom, limits, enc, F0=F0,
                             min_spacing_deg=min_spacing_deg, range_margin_deg=range_margin_deg,
                             rom_margin_deg=rom_margin_deg, axis_weights=axis_weights, rom_on=rom_on)
        tried.append({"n": n, "stage": "ipopt", "status": opt.status, "solve_time_s": round(opt.solve_time_s, 2)})
        if math.isfinite(opt.objective_deg2):
            ref = opt.poses_deg
            try:
                # the refined poses may lie further apart: drop the least useful ones until the tour fits
                while True:
                    ref_o = ref[order_tour(ref, limits, start_deg)]
                    total = schedule(ref_o, limits, settle_s, start_deg, mirrored=o.mirrored)[1]
                    if total <= duration_s + 1e-9 or len(ref) <= 4:
                        break
                    costs = [_evaluate(np.delete(ref, i, axis=0), pts, w, enc, F0, axis_weights)[2]
                             for i in range(len(ref))]
                    ref = np.delete(ref, int(np.argmin(costs)), axis=0)
                greedy_cost = _evaluate(poses, pts, w, enc, F0, axis_weights)[2]
                if safe is not None and not _safe_for(safe, ref_o, rom, rom_margin_deg, cond).all():
                    tried.append({"n": len(ref_o), "stage": "ipopt", "status": f"rejected: outside the ROM of {who}"})
                elif total <= duration_s + 1e-9 and _evaluate(ref_o, pts, w, enc, F0, axis_weights)[2] <= greedy_cost:
                    poses, status = ref_o, opt.status
            except ChainError as exc:  # a refined pose at the edge of some prior point's reach: keep the greedy
                tried.append({"n": n, "stage": "ipopt", "status": f"rejected: {exc}"})
    pulled = None
    if safe is not None:  # the moves between the poses inside too, for every guarded patient
        say(f"pulling in the poses whose moves leave the ROM of {who}")
        guarded = np.vstack([pts if rom_on == "all" else pts[:1], safe]) if o.safety is not None else safe
        poses, pulled = pull_in_path(poses, limits, rom, guarded, start_deg,
                                     o.safety.every if o.safety is not None else PopulationSafety.every,
                                     min_conditioning=max(0.0, cond - 0.05), mirrored=o.mirrored)
    arrive, total = schedule(poses, limits, settle_s, start_deg, mirrored=o.mirrored)
    exp, nom, _ = _evaluate(poses, pts, w, enc, F0, axis_weights)
    if not math.isfinite(exp["ttj"]):
        raise Degenerate(f"the {len(poses)} poses that fit inside the ROM{' for ' + who if safe is not None else ''} "
                         "cannot determine the axes (singular information): the ROM is too small for this design")
    st = np.array([[p.alpha_deg, p.beta_deg] for p in solve_path(chain_of(pts[0]), poses[:, 0], poses[:, 1])])
    return Design(poses, arrive, total, exp, nom,
                  {"alpha": (float(st[:, 0].min()), float(st[:, 0].max())),
                   "beta": (float(st[:, 1].min()), float(st[:, 1].max()))},
                  DesignInfo(status=status, tried=tried, n_candidates=len(cand), prior_points=pts.tolist(),
                             prior_weights=w.tolist(), settle_s=settle_s, min_spacing_deg=min_spacing_deg,
                             rom_deg=[rom.df, rom.pf, rom.inv, rom.ev], rom_on=rom_on, side="right", rest=enc.rest,
                             rest_spread_counts=(enc.edge_coast_sd_counts if enc.rest == "edge-outward" else None),
                             pull_in_rounds=pulled, solve_time_s=time.perf_counter() - t_start))


def _safe_for(patients: np.ndarray, poses_deg: np.ndarray, rom: Rom, margin_deg: float, cond: float) -> np.ndarray:
    """Per pose: inside the ROM less ``margin_deg``, and reachable with conditioning ``cond``, for every patient."""
    return excess_matrix(patients, poses_deg, rom, min_conditioning=cond).max(axis=0) <= -margin_deg
