"""Optimal excitation design: which gimbal poses, in which order, identify a patient's axes best.

The acquisition is stop-and-go: the rig moves (ruckig, jerk-limited, rest to rest) to each pose,
settles, and records one sample (ψ, θ, φ). For a time budget T the design chooses the poses
``(ψ_i, θ_i)`` that minimise the *expected* Cramér-Rao bound of the two axis directions over a
prior population of patients (:class:`identification.fisher.AxisPrior`, Isman & Inman 1969,
Inman 1976), i.e. an A-optimal Bayesian design::

    min_{ψ,θ}  Σ_k w_k · (sd_T,k² + sd_S,k²)        sd² from F_k⁻¹,  F_k = F₀,k + Σ_i F(axes_k, pose_i)

solved with CasADi/Ipopt. Because the same gimbal pose bends each prior patient's ankle
differently, every prior point k carries its own joint angles and platform yaw (α_ki, β_ki, φ_ki)
as decision variables tied to the pose by the closed-chain equation
``R(T_k,α)R(S_k,β) = Rz(ψ)Rx(θ)Ry(φ)`` (3 equality constraints each). Constraints:

* patient ROM on the joint angles, −PF ≤ DF ≤ DF, −EV ≤ INV ≤ INV (clinical signs from
  :meth:`PatientModel.clinical_signs`), optionally shrunk by a margin. **Safety criterion**
  (default ``rom_on="all"``): the ROM holds for *every* point of the prior set — the mean and the
  cubature points at mean ± 2σ along each axis — not just the nominal patient; the device is not
  back-drivable, so a pose must be within the ROM of any plausible patient it may be used on.
  ``rom_on="nominal"`` imposes it on the mean only. :func:`population_rom_excess` measures how
  far beyond the ROM a pattern takes a population drawn from the prior (reported by the CLI);
* the ROM along the path between the poses too: ruckig's time-synchronised moves are curved in
  (ψ, θ), and the closed chain bends them further in the joint angles, so between two poses on the
  ROM boundary the foot can go past it (up to ~0.9° for a 2σ-deviated patient). :func:`design` checks the
  whole path, sweep and stop-and-go route, every 50 ms for each prior point the ROM is imposed on,
  and designs again with the ROM shrunk by the excess until it is within
  :data:`PATH_ROM_TOL_DEG` (``info["path_attempts"]``);
* the rig's gimbal range (RIG.toml) on ψ, θ, less a margin;
* every pose reachable by every prior point (implied by the chain constraints);
* a minimum spacing between poses (default 1.5°, six gimbal counts), so every sample follows a
  real move — re-reading a pose without moving does not give an independent reading on a rig.

The number of poses is chosen so the stop-and-go tour fits the budget: time per pose = ruckig
move time + settle time; the poses are ordered by a nearest-neighbour tour from neutral improved
by 2-opt on the exact ruckig move times, ending back at neutral. The initial guess is a greedy
(sequential A-optimal) selection from a candidate grid of feasible poses (the closed chain solved
for the whole grid at once, :func:`ankle_ocp.chain.solve_chains`); Ipopt then moves each pose within ±3° of it.

The bound is that of the measurement model ``encoders`` (:mod:`identification.fisher`): uniform
quantisation, or for ``hil.acquire``'s default outward approach the ``edge-outward`` rest model,
in which each gimbal reads off by ±δ_g (the side it entered the count from) plus a small spread,
δ_ψ, δ_θ marginalised as two shared nuisance unknowns (the information matrices are then 6×6 and
the objective takes the axes' block of their inverse). The entry signs are fixed at the greedy
poses during the Ipopt refinement; every evaluation afterwards uses each pose's own signs.

With the population prior and this criterion a one-shot design is conservative (a broad prior
leaves little room inside everybody's ROM), so the default workflow of ``ankle-ocp design`` is
two-stage: a short safe first pattern, then :mod:`identification.sequential` re-optimises the rest
for the patient's estimate, whose prior is narrow.

:func:`design` is the entry point (``ankle-ocp design``); its poses and arrival times are written
by :func:`ankle_ocp.formats.pattern.write_pattern_csv` as the file ``acquire --pattern`` reads.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from functools import lru_cache

import casadi as ca
import numpy as np

from ankle_ocp import kinematics as kin
from ankle_ocp.chain import ChainError, ChainModel, solve_chains, solve_path
from ankle_ocp.encoders import EncoderModel, pre_pose
from ankle_ocp.errors import BadInput, SolverFailure
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.moves import move_duration, rest_to_rest_path
from ankle_ocp.rom import Rom
from identification.fisher import (DEFAULT_PRIOR, AxisPrior, axis_variances, joint_information, pose_signs,
                                   rest_prior_information, sample_information, sample_information_rest, shared_size)

#: default settle time at each pose after the jerk-limited move has ended (servo dead band), s
SETTLE_S = 0.3
#: default minimum distance between two poses in gimbal space, deg
MIN_SPACING_DEG = 1.5
#: default margin kept from the rig's gimbal range, deg
RANGE_MARGIN_DEG = 1.0
#: how far (deg, per gimbal) the Ipopt refinement may move each pose from its greedy position
TRUST_DEG = 3.0
#: the path between the poses may leave the ROM by at most this (deg; the joint angles along it are
#: checked every 50 ms); beyond it :func:`design` pulls the poses in by the excess ...
PATH_ROM_TOL_DEG = 0.05
#: ... and designs again, at most this many times in all
PATH_ROM_ATTEMPTS = 4


# --- patient range of motion -----------------------------------------------------------------

# --- jerk-limited move times and the tour ----------------------------------------------------

def _time_matrix(pts: np.ndarray, limits: RigLimits) -> np.ndarray:
    n = len(pts)
    M = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            M[i, j] = M[j, i] = move_duration(pts[i], pts[j], limits, whole_periods=True)
    return M


def order_tour(poses_deg: np.ndarray, limits: RigLimits, start_deg=(0.0, 0.0)) -> np.ndarray:
    """Visiting order of ``poses_deg``: nearest neighbour from ``start`` then 2-opt on ruckig times.

    The tour starts and ends at ``start`` (neutral): returns the permutation of the poses.
    """
    poses = np.asarray(poses_deg, float)
    n = len(poses)
    pts = np.vstack([np.asarray(start_deg, float), poses])
    M = _time_matrix(pts, limits)
    # nearest neighbour
    tour = [0]
    left = set(range(1, n + 1))
    while left:
        j = min(left, key=lambda k: (M[tour[-1], k], k))
        tour.append(j)
        left.remove(j)
    tour.append(0)
    # 2-opt (closed tour through neutral)
    improved = True
    while improved:
        improved = False
        for i in range(1, n):
            for j in range(i + 1, n + 1):
                a, b, c, d = tour[i - 1], tour[i], tour[j], tour[j + 1]
                if M[a, c] + M[b, d] < M[a, b] + M[c, d] - 1e-9:
                    tour[i:j + 1] = tour[i:j + 1][::-1]
                    improved = True
    return np.array(tour[1:-1]) - 1


#: extra time at the outward approach's pre-pose, s (the two legs plus SETTLE_S already cover
#: hil.acquire's 40 ms steady-reading wait)
PRE_SETTLE_S = 0.0


def schedule(poses_deg: np.ndarray, limits: RigLimits, settle_s: float = SETTLE_S,
             start_deg=(0.0, 0.0), approach: str = "outward") -> tuple[np.ndarray, float]:
    """Planned arrival time at each pose (s) and the total time including the return to neutral.

    ``approach`` follows ``hil.acquire``: ``outward`` (its default) first goes to a pre-pose two
    counts nearer neutral and steps into the count from there, so each pose costs two moves.
    """
    t = 0.0
    prev = np.asarray(start_deg, float)
    arrive = []
    for p in np.asarray(poses_deg, float):
        if approach == "outward":
            pre = pre_pose(p)
            t += (move_duration(prev, pre, limits, whole_periods=True) + PRE_SETTLE_S
                  + move_duration(pre, p, limits, whole_periods=True))
        else:
            t += move_duration(prev, p, limits, whole_periods=True)
        arrive.append(t)
        t += settle_s
        prev = p
    t += move_duration(prev, start_deg, limits, whole_periods=True)
    return np.array(arrive), t


# --- feasibility ----------------------------------------------------------------------------

def _chain(axes_deg) -> ChainModel:
    """The closed chain of rig-frame axis angles (θz, θy, φz, φy) in degrees."""
    return ChainModel.from_angles(np.radians(axes_deg))


def _chain_states(axes_deg, poses_deg: np.ndarray, min_conditioning: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    return solve_chains(_chain(axes_deg), P[:, 0], P[:, 1], min_conditioning=min_conditioning)


def candidate_poses(prior_pts: np.ndarray, rom: Rom, limits: RigLimits, step_deg: float = 1.5,
                    range_margin_deg: float = RANGE_MARGIN_DEG, rom_margin_deg: float = 0.0,
                    rom_on: str = "nominal") -> tuple[np.ndarray, np.ndarray]:
    """Grid of gimbal poses inside the rig range whose nominal joint angles are within the ROM and
    that every prior patient can reach. Returns poses (m, 2) deg and states (k, m, 3) rad."""
    lo = limits.lower_deg + range_margin_deg
    hi = limits.upper_deg - range_margin_deg
    ps = np.arange(math.ceil(lo[0] / step_deg) * step_deg, hi[0] + 1e-9, step_deg)
    ts = np.arange(math.ceil(lo[1] / step_deg) * step_deg, hi[1] + 1e-9, step_deg)
    grid = np.stack(np.meshgrid(ps, ts, indexing="ij"), -1).reshape(-1, 2)
    states = []
    keep = np.ones(len(grid), bool)
    for j, p in enumerate(prior_pts):
        st, ok = _chain_states(p, grid)
        keep &= ok
        if j == 0 or rom_on == "all":
            jlo, jhi = rom.joint_box_rad(p, rom_margin_deg)
            keep &= np.all(st[:, :2] >= jlo, axis=1) & np.all(st[:, :2] <= jhi, axis=1)
        states.append(st)
    if not keep.any():
        raise SolverFailure("no gimbal pose is inside both the patient's ROM and the rig's range "
                            "(and reachable for the prior population of axes)")
    return grid[keep], np.array(states)[:, keep]


def _greedy(cand: np.ndarray, states: np.ndarray, prior_pts: np.ndarray, w: np.ndarray, n: int,
            enc: EncoderModel, F0: np.ndarray | None, min_spacing_deg: float,
            axis_weights: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Sequential A-optimal selection of n candidates (rank-3 updates), respecting the spacing.

    The information is about the shared unknowns (:func:`~identification.fisher.shared_size`: the
    axis angles, plus the rest offsets δ for an edge-outward rest model, whose prior is in ``F0``
    or added here); the score is the weighted axis variance of its inverse (δ marginalised)."""
    k, m = len(prior_pts), len(cand)
    p = shared_size(enc)
    sig = np.radians(enc.sigma_deg())
    sg = pose_signs(enc, cand).T
    f = (sample_information() if p == 4 else sample_information_rest()).map(m)
    Fi = np.empty((k, m, p, p))
    for j, ax in enumerate(prior_pts):
        meas = np.column_stack([np.radians(cand), states[j, :, 2]])
        args = (np.radians(ax), states[j, :, :2].T, meas.T, sig) + ((sg,) if p == 6 else ())
        Fm = np.asarray(f(*args))
        Fi[j] = Fm.reshape(p, m, p).transpose(1, 0, 2)
    base = rest_prior_information(enc) + 1e-6 * np.eye(p)
    F = np.array([F0[j] if F0 is not None else base for j in range(k)])
    axr = np.radians(prior_pts)
    wt = np.zeros((k, p))
    wt[:, :4] = np.stack([np.ones(k), np.cos(axr[:, 0]) ** 2, np.ones(k), np.cos(axr[:, 2]) ** 2], axis=1)
    wt[:, :4] *= np.repeat(np.asarray(axis_weights, float), 2)[None, :]
    chosen = []
    ok = np.ones(m, bool)
    for _ in range(n):
        if not ok.any():
            break
        score = np.zeros(m)
        for j in range(k):
            Fn = F[j][None] + Fi[j]
            C = np.linalg.inv(Fn)
            score += w[j] * np.einsum("mii,i->m", C, wt[j])
        score[~ok] = np.inf
        best = int(np.argmin(score))
        chosen.append(best)
        F += Fi[:, best]
        ok &= np.hypot(*(cand - cand[best]).T) >= min_spacing_deg - 1e-9
    return np.array(chosen)


@lru_cache(maxsize=None)
def _fsum(n: int, p: int = 4) -> ca.Function:
    """Sum of n per-sample informations (``sample_information`` mapped, reduced over the samples;
    p = 6: ``sample_information_rest``, whose entry signs are per sample)."""
    if p == 4:
        return sample_information().map("fsum", "serial", n, [0, 3], [0])
    return sample_information_rest().map("fsum_rest", "serial", n, [0, 3], [0])


@lru_cache(maxsize=32)
def _node_functions(n: int, axis_weights: tuple[float, float], sig: tuple[float, float, float], p: int = 4
                    ) -> tuple[ca.Function, ca.Function]:
    """SX functions of one prior node over n poses: the weighted axis variance (deg²) of
    ``F₀ + Σᵢ F(axes, poseᵢ)`` (p×p; p = 6 with the rest offsets δ, marginalised by taking the
    axes' block of the inverse; the entry signs are an input, fixed during a solve) and the
    closed-chain residuals (3n)."""
    P = ca.SX.sym("P", 2, n)
    Q = ca.SX.sym("Q", 3, n)
    ax = ca.SX.sym("ax", 4)
    F0 = ca.SX.sym("F0", p, p)
    Sg = ca.SX.sym("signs", 2, n)
    args = (ax, Q[0:2, :], ca.vertcat(P, Q[2, :]), ca.DM(sig)) + ((Sg,) if p == 6 else ())
    F = F0 + _fsum(n, p)(*args)
    C = ca.solve(F, ca.SX.eye(p))
    vt, vs = axis_variances(C, ax)
    obj = ca.Function("node_obj", [P, Q, ax, F0, Sg], [(axis_weights[0] * vt + axis_weights[1] * vs) * (180 / math.pi) ** 2])
    T, S = kin.axis_from_angles(ax[0], ax[1]), kin.axis_from_angles(ax[2], ax[3])
    res = [kin.rotation_error(kin.platform_rotation(P[0, i], P[1, i], Q[2, i]), kin.foot_rotation(T, S, Q[0, i], Q[1, i]))
           for i in range(n)]
    chain = ca.Function("node_chain", [P, Q, ax], [ca.vertcat(*res)])
    return obj, chain


# --- the design NLP -------------------------------------------------------------------------

@dataclass
class PoseOptimum:
    poses_deg: np.ndarray
    states: np.ndarray          # (k, n, 3) rad
    objective_deg2: float
    status: str
    solve_time_s: float


def optimise_poses(init_deg: np.ndarray, init_states: np.ndarray, prior_pts: np.ndarray, w: np.ndarray,
                   rom: Rom, limits: RigLimits, enc: EncoderModel, *, F0: np.ndarray | None = None,
                   min_spacing_deg: float = MIN_SPACING_DEG, range_margin_deg: float = RANGE_MARGIN_DEG,
                   rom_margin_deg: float = 0.0, max_iter: int = 200,
                   axis_weights: tuple[float, float] = (1.0, 1.0), rom_on: str = "nominal",
                   trust_deg: float | None = TRUST_DEG) -> PoseOptimum:
    """Refine the poses with Ipopt (see module docstring). ``prior_pts[0]`` carries the ROM constraint."""
    n, k = len(init_deg), len(prior_pts)
    sig = np.radians(enc.sigma_deg())
    p = shared_size(enc)
    # the sides the gimbals enter their counts from, fixed at the initial poses for the solve
    # (a pose that crosses zero flips them: the result is re-evaluated with its own signs)
    sg = ca.DM(pose_signs(enc, init_deg).T)
    # one SX function per prior node for the objective and for the chain (built once per n and
    # cached), glued by a small MX graph of k calls: cheap to build and cheap to differentiate
    obj_f, chain_f = _node_functions(n, tuple(float(v) for v in axis_weights), tuple(float(v) for v in sig), p)
    nx = 2 * n + 3 * n * k
    xm = ca.MX.sym("x", nx)
    off = 2 * n
    P = ca.reshape(xm[0:2 * n], 2, n)
    Q = [ca.reshape(xm[off + 3 * n * j: off + 3 * n * (j + 1)], 3, n) for j in range(k)]
    xs = ca.SX.sym("x", nx)  # the same variables in SX, for the constraints (sparse SX Jacobian)
    Ps = ca.reshape(xs[0:2 * n], 2, n)
    Qs = [ca.reshape(xs[off + 3 * n * j: off + 3 * n * (j + 1)], 3, n) for j in range(k)]
    J = 0
    g, lbg, ubg = [], [], []
    for j in range(k):
        ax = ca.DM(np.radians(prior_pts[j]))
        f0 = ca.DM(F0[j]) if F0 is not None else ca.DM(rest_prior_information(enc))
        J = J + float(w[j]) * obj_f(P, Q[j], ax, f0, sg)
        g.append(chain_f(Ps, Qs[j], ax))
        lbg += [0.0] * (3 * n)
        ubg += [0.0] * (3 * n)
    # spacing between pairs of poses that can meet inside their trust regions (all pairs without one)
    if min_spacing_deg > 0 and n > 1:
        ii, jj = np.triu_indices(n, 1)
        if trust_deg is not None:
            dist = np.hypot(*(np.asarray(init_deg)[ii] - np.asarray(init_deg)[jj]).T)
            near = dist < min_spacing_deg + 2 * math.sqrt(2) * trust_deg + 1e-9
            ii, jj = ii[near], jj[near]
        d = Ps[:, ii.tolist()] - Ps[:, jj.tolist()]
        g.append(ca.vec(ca.sum1(d * d)))
        lbg += [math.radians(min_spacing_deg) ** 2] * len(ii)
        ubg += [ca.inf] * len(ii)
    lbx = np.full(nx, -np.inf)
    ubx = np.full(nx, np.inf)
    lo = np.radians(limits.lower_deg + range_margin_deg)
    hi = np.radians(limits.upper_deg - range_margin_deg)
    lbx[0:2 * n] = np.tile(lo, n)
    ubx[0:2 * n] = np.tile(hi, n)
    if trust_deg is not None:  # each pose moves at most trust_deg per gimbal from its initial guess
        p0 = np.radians(np.asarray(init_deg, float)).reshape(-1)
        lbx[0:2 * n] = np.maximum(lbx[0:2 * n], p0 - math.radians(trust_deg))
        ubx[0:2 * n] = np.minimum(ubx[0:2 * n], p0 + math.radians(trust_deg))
    for j in range(k):
        blk = slice(off + 3 * n * j, off + 3 * n * (j + 1))
        lb = np.tile([-1.5, -1.5, -1.5], n)
        ub = np.tile([1.5, 1.5, 1.5], n)
        if j == 0 or rom_on == "all":
            jlo, jhi = rom.joint_box_rad(prior_pts[j], rom_margin_deg)
            lb = np.tile([jlo[0], jlo[1], -1.5], n)
            ub = np.tile([jhi[0], jhi[1], 1.5], n)
        lbx[blk], ubx[blk] = lb, ub
    x0 = np.concatenate([np.radians(init_deg).reshape(-1)] + [init_states[j].reshape(-1) for j in range(k)])
    x0 = np.clip(x0, lbx, ubx)
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.max_iter": max_iter,
            "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 5,
            "ipopt.hessian_approximation": "limited-memory", "ipopt.mu_strategy": "adaptive"}
    solver = ca.nlpsol("design", "ipopt", {"x": xm, "f": J, "g": ca.Function("design_g", [xs], [ca.vertcat(*g)])(xm)}, opts)
    t0 = time.perf_counter()
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    dt = time.perf_counter() - t0
    status = solver.stats()["return_status"]
    xs = np.asarray(sol["x"]).ravel()
    poses = np.degrees(xs[:2 * n].reshape(n, 2))
    states = np.array([xs[off + 3 * n * j: off + 3 * n * (j + 1)].reshape(n, 3) for j in range(k)])
    gv = np.asarray(sol["g"]).ravel()
    viol = max(float(np.max(np.abs(gv[:3 * n * k]))) if k else 0.0,
               float(np.max(np.r_[0.0, np.asarray(lbg[3 * n * k:]) - gv[3 * n * k:]])))
    ok = status in ("Solve_Succeeded", "Solved_To_Acceptable_Level") or (viol < 1e-8 and status == "Maximum_Iterations_Exceeded")
    if not ok:
        return PoseOptimum(init_deg, init_states, math.inf, status, dt)
    return PoseOptimum(poses, states, float(sol["f"]), status, dt)


# --- the whole design -----------------------------------------------------------------------

@dataclass
class Design:
    poses_deg: np.ndarray                 # (n, 2) in visiting order
    arrival_s: np.ndarray                 # planned arrival time at each pose
    total_s: float                        # including the return to neutral
    expected_sd_deg: dict[str, float]     # prior-averaged bound (root mean variance)
    nominal_sd_deg: dict[str, float]      # bound for the prior's nominal axes
    joint_range_deg: dict[str, tuple[float, float]]  # nominal α, β reached
    info: dict = field(default_factory=dict)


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
            nom = {"ttj": math.degrees(math.sqrt(t2)), "stj": math.degrees(math.sqrt(s2))}
        vt += wj * t2
        vs += wj * s2
    ws = float(np.sum(w))
    obj = math.degrees(math.degrees(axis_weights[0] * vt + axis_weights[1] * vs))
    return {"ttj": math.degrees(math.sqrt(vt / ws)), "stj": math.degrees(math.sqrt(vs / ws))}, nom, obj


def prior_set(prior: AxisPrior, kind: str) -> tuple[np.ndarray, np.ndarray]:
    pts, w = prior.points(kind)
    if kind == "cubature":  # the nominal must be in the set (ROM constraint), with weight 0
        pts = np.vstack([np.asarray(prior.mean_deg, float), pts])
        w = np.concatenate([[0.0], w])
    return pts, w


def design(rom: Rom | None = None, limits: RigLimits | None = None, duration_s: float = 60.0, *,
           encoders: EncoderModel | None = None, prior: AxisPrior = DEFAULT_PRIOR, prior_kind: str = "cubature+mean",
           settle_s: float = SETTLE_S, min_spacing_deg: float = MIN_SPACING_DEG,
           range_margin_deg: float = RANGE_MARGIN_DEG, rom_margin_deg: float = 0.0, refine: bool = True,
           F0: np.ndarray | None = None, start_deg=(0.0, 0.0), max_poses: int = 400,
           axis_weights: tuple[float, float] = (1.0, 1.0), rom_on: str = "all", side: str = "right",
           progress=None) -> Design:
    """Choose and order the poses of a stop-and-go acquisition that fits ``duration_s``.

    ``encoders``: the measurement model the bound assumes (default the paper's encoders with
    uniform quantisation; ``ankle-ocp design`` defaults to the ``edge-outward`` rest model of
    ``hil.acquire``'s outward approach, whose per-gimbal rest offsets δ are marginalised).

    ``F0`` (k, p, p): information already gathered about the shared unknowns (p = 4 axis angles,
    6 with the rest offsets δ, including their prior once: :func:`identification.sequential.
    acquired_information`), per prior point (sequential design), for the prior in the right-foot
    frame (for ``side="left"``: of the mirrored poses, see below).

    Safety criterion (``rom_on``): ``"all"`` (default) — every pose keeps the joint angles inside
    the ROM for *every* point of the prior set (the mean and the cubature points at mean ± 2σ along
    each axis), so the ROM holds for the nominal patient and for each 2σ-deviated one;
    ``"nominal"`` — the ROM is imposed for the prior's mean only (more excitation, but a deviated
    patient is taken beyond the ROM; :func:`population_rom_excess` measures by how much).
    Every pose is always reachable (a closed-chain solution exists) for every prior point.

    ``side="left"``: the prior and ROM stay in the right-foot anatomical frame; a left foot at rig
    pose (ψ, θ) is the mirror image (Z → −Z) of a right foot at (ψ, −θ) with the same anatomical
    axes, so the design is made for the right foot with the θ range mirrored and its θ negated.
    ``progress(text)``: called at the start of each step (for a progress display).
    """
    if side not in ("right", "left"):
        raise BadInput(f"side must be right or left, got {side!r}", where="--side")
    if rom_on not in ("all", "nominal"):
        raise ValueError(rom_on)
    rom = rom or Rom()
    limits = limits or RigLimits()
    if side == "left":
        (p_lo, p_hi), (t_lo, t_hi) = limits.range_deg
        d = design(rom, replace(limits, range_deg=((p_lo, p_hi), (-t_hi, -t_lo))), duration_s, encoders=encoders,
                   prior=prior, prior_kind=prior_kind, settle_s=settle_s, min_spacing_deg=min_spacing_deg,
                   range_margin_deg=range_margin_deg, rom_margin_deg=rom_margin_deg, refine=refine, F0=F0,
                   start_deg=(start_deg[0], -start_deg[1]), max_poses=max_poses, axis_weights=axis_weights,
                   rom_on=rom_on, side="right", progress=progress)
        d.poses_deg = d.poses_deg * np.array([1.0, -1.0])
        d.info["side"] = "left"
        return d
    say = progress or (lambda text: None)
    enc = encoders or EncoderModel.paper()
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise BadInput(f"expected a positive duration in seconds, got {duration_s:g}", where="--duration-s")
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise BadInput(f"expected a settle time >= 0 s, got {settle_s:g}", where="--settle-s")
    t_start = time.perf_counter()
    pts, w = prior_set(prior, prior_kind)
    # the ROM is imposed at the poses; the jerk-limited path between two poses on the ROM boundary
    # can bulge beyond it, and the device is not
    # back-drivable: pull every pose in by the excess found and design again until the path is
    # inside too (for every prior point the ROM is imposed on)
    path_pts = pts if rom_on == "all" else pts[:1]
    margin, attempts = rom_margin_deg, []
    for attempt in range(PATH_ROM_ATTEMPTS):
        d = _design_at_margin(rom, limits, duration_s, enc, pts, w, settle_s=settle_s,
                              min_spacing_deg=min_spacing_deg, range_margin_deg=range_margin_deg,
                              rom_margin_deg=margin, refine=refine, F0=F0, start_deg=start_deg,
                              max_poses=max_poses, axis_weights=axis_weights, rom_on=rom_on, say=say)
        excess = path_rom_excess_deg(d.poses_deg, limits, rom, path_pts, start_deg=start_deg, approach="both")
        attempts.append({"rom_margin_deg": round(margin, 3), "path_excess_deg": round(excess, 3),
                         "n": len(d.poses_deg)})
        if excess <= PATH_ROM_TOL_DEG or not math.isfinite(excess):
            break
        margin += excess + PATH_ROM_TOL_DEG
        if attempt + 1 < PATH_ROM_ATTEMPTS:
            say(f"path {excess:.2f} deg beyond the ROM between poses: ROM margin {margin:.2f} deg")
    d.info.update(solve_time_s=time.perf_counter() - t_start, rom_margin_deg=attempts[-1]["rom_margin_deg"],
                  path_rom_excess_deg=excess, path_attempts=attempts)
    return d


def path_rom_excess_deg(poses_deg: np.ndarray, limits: RigLimits, rom: Rom, axes_pts, side: str = "right",
                        start_deg=(0.0, 0.0), every: int = 5, approach: str = "sweep") -> float:
    """Largest excursion (deg) beyond the ROM along the jerk-limited path start → poses → neutral
    (:func:`ankle_ocp.moves.rest_to_rest_path`, every ``every``-th control period), for each
    patient axes in ``axes_pts`` (k, 4) or one (4,); inf if some point of it is unreachable.

    ``approach``: ``sweep`` — straight through the poses (``acquire --continuous``); ``outward`` —
    ``hil.acquire``'s stop-and-go route, via each pose's pre-pose; ``both`` — the larger."""
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    if approach == "both":
        return max(path_rom_excess_deg(P, limits, rom, axes_pts, side, start_deg, every, a) for a in ("sweep", "outward"))
    if approach not in ("sweep", "outward"):
        raise ValueError(approach)
    via = P if approach == "sweep" else np.stack([np.array([pre_pose(p), p]) for p in P]).reshape(-1, 2)
    _, path, _, _ = rest_to_rest_path(np.vstack([via, np.zeros((1, 2))]), limits, start_deg)
    path = np.vstack([path[::every], via])
    return max(rom_excess_deg(ax, path, rom, side) for ax in np.atleast_2d(np.asarray(axes_pts, float)))


def _design_at_margin(rom: Rom, limits: RigLimits, duration_s: float, enc: EncoderModel, pts: np.ndarray,
                      w: np.ndarray, *, settle_s: float, min_spacing_deg: float, range_margin_deg: float,
                      rom_margin_deg: float, refine: bool, F0: np.ndarray | None, start_deg,
                      max_poses: int, axis_weights: tuple[float, float], rom_on: str, say) -> Design:
    """:func:`design` for a right foot with the ROM shrunk by ``rom_margin_deg`` at the poses."""
    t_start = time.perf_counter()
    say("candidate poses")
    cand, cstates = candidate_poses(pts, rom, limits, step_deg=min(1.5, max(min_spacing_deg, 0.5)),
                                    range_margin_deg=range_margin_deg, rom_margin_deg=rom_margin_deg,
                                    rom_on=rom_on)
    # how many poses fit: size with the (fast) greedy design, then refine that many with Ipopt
    say("greedy design and tour")
    typical = move_duration((0, 0), (3 * max(min_spacing_deg, 1.0), 0), limits, whole_periods=True) + settle_s
    n = int(max(4, min(max_poses, duration_s // typical)))
    tried = []
    fits: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for _ in range(20):
        sel = _greedy(cand, cstates, pts, w, n, enc, F0, min_spacing_deg, axis_weights)
        n_sel = len(sel)  # the feasible region may not hold n poses at this spacing
        poses = cand[sel][order_tour(cand[sel], limits, start_deg)]
        total = schedule(poses, limits, settle_s, start_deg)[1]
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
                    total = schedule(ref_o, limits, settle_s, start_deg)[1]
                    if total <= duration_s + 1e-9 or len(ref) <= 4:
                        break
                    costs = [_evaluate(np.delete(ref, i, axis=0), pts, w, enc, F0, axis_weights)[2]
                             for i in range(len(ref))]
                    ref = np.delete(ref, int(np.argmin(costs)), axis=0)
                greedy_cost = _evaluate(poses, pts, w, enc, F0, axis_weights)[2]
                if total <= duration_s + 1e-9 and _evaluate(ref_o, pts, w, enc, F0, axis_weights)[2] <= greedy_cost:
                    poses, status = ref_o, opt.status
            except ChainError as exc:  # a refined pose at the edge of some prior point's reach: keep the greedy
                tried.append({"n": n, "stage": "ipopt", "status": f"rejected: {exc}"})
    arrive, total = schedule(poses, limits, settle_s, start_deg)
    best = (poses, arrive, total, status)
    poses, arrive, total, status = best
    exp, nom, _ = _evaluate(poses, pts, w, enc, F0, axis_weights)
    st = np.array([[p.alpha_deg, p.beta_deg] for p in solve_path(_chain(pts[0]), poses[:, 0], poses[:, 1])])
    return Design(poses, arrive, total, exp, nom,
                  {"alpha": (float(st[:, 0].min()), float(st[:, 0].max())),
                   "beta": (float(st[:, 1].min()), float(st[:, 1].max()))},
                  {"tried": tried, "status": status, "n_candidates": len(cand), "prior_points": pts.tolist(),
                   "prior_weights": w.tolist(), "settle_s": settle_s, "solve_time_s": time.perf_counter() - t_start,
                   "rom_deg": [rom.df, rom.pf, rom.inv, rom.ev], "min_spacing_deg": min_spacing_deg,
                   "rom_on": rom_on, "side": "right", "rest": enc.rest,
                   "rest_spread_counts": (enc.edge_coast_sd_counts if enc.rest == "edge-outward" else None)})


def rom_excess_deg(axes_deg, poses_deg: np.ndarray, rom: Rom, side: str = "right") -> float:
    """Largest excursion (deg) beyond the ROM at ``poses_deg`` (rig frame) for a patient with these
    anatomical axes (0 = inside; inf = some pose unreachable: the rig would force the foot)."""
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    if side == "left":
        P = P * np.array([1.0, -1.0])
    st, ok = _chain_states(axes_deg, P, min_conditioning=0.0)
    if not ok.all():
        return math.inf
    s_df, s_inv = PatientModel(*axes_deg).clinical_signs()
    df, inv = s_df * np.degrees(st[:, 0]), s_inv * np.degrees(st[:, 1])
    return float(max(0.0, df.max() - rom.df, -df.min() - rom.pf, inv.max() - rom.inv, -inv.min() - rom.ev))


def population_rom_excess(poses_deg: np.ndarray, rom: Rom, prior: AxisPrior = DEFAULT_PRIOR, n: int = 1000,
                          seed: int = 0, side: str = "right") -> dict:
    """How far beyond the ROM the poses take a plausible population: ``n`` patients drawn from the
    (Gaussian) prior. Returns the fraction inside the ROM, the fraction that cannot reach some pose,
    and the median / 90th / 95th percentile of the per-patient excess (deg; inf if unreachable)."""
    rng = np.random.default_rng(seed)
    pop = np.asarray(prior.mean_deg) + rng.standard_normal((n, 4)) * np.asarray(prior.sd_deg)
    ex = np.array([rom_excess_deg(a, poses_deg, rom, side) for a in pop])
    q = lambda p: float(np.quantile(ex, p, method="higher"))  # noqa: E731  (inf-safe order statistic)
    return {"inside": float(np.mean(ex <= 1e-6)), "unreachable": float(np.mean(~np.isfinite(ex))),
            "p50_deg": q(0.5), "p90_deg": q(0.9), "p95_deg": q(0.95), "n": n}
