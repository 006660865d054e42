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

* patient ROM on the joint angles of the prior's nominal axes: −PF ≤ DF ≤ DF, −EV ≤ INV ≤ INV
  (clinical signs from :meth:`PatientModel.clinical_signs`), optionally shrunk by a margin;
* the rig's gimbal range (RIG.toml) on ψ, θ, less a margin;
* every pose reachable by every prior patient (implied by the chain constraints);
* a minimum spacing between poses (default 1.5°, six gimbal counts), so every sample follows a
  real move — re-reading a pose without moving does not give an independent reading on a rig.

The number of poses is chosen so the stop-and-go tour fits the budget: time per pose = ruckig
move time + settle time; the poses are ordered by a nearest-neighbour tour from neutral improved
by 2-opt on the exact ruckig move times, ending back at neutral. The initial guess is a greedy
(sequential A-optimal) selection from a candidate grid of feasible poses.

:func:`design` is the entry point (``ankle-ocp design``); :func:`write_pattern_csv` writes the
``psi_deg, theta_deg, t_s`` file ``hil.patterns.parse_pattern`` reads.
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory as _RTraj

from ankle_ocp import kinematics as kin
from ankle_ocp.errors import BadInput, SolverFailure
from ankle_ocp.model import PatientModel
from hil.encoders import EncoderModel
from hil.twin import ChainError, ClosedChain
from identification.fisher import DEFAULT_PRIOR, AxisPrior, axis_variances, information, sample_information
from trajectories.limits import RigLimits

#: default settle time at each pose after the jerk-limited move has ended (servo dead band), s
SETTLE_S = 0.3
#: default minimum distance between two poses in gimbal space, deg
MIN_SPACING_DEG = 1.5
#: default margin kept from the rig's gimbal range, deg
RANGE_MARGIN_DEG = 1.0


# --- patient range of motion -----------------------------------------------------------------

@dataclass(frozen=True)
class Rom:
    """Patient range of motion, degrees (all positive): dorsiflexion, plantarflexion, inversion, eversion."""

    df: float = 20.0
    pf: float = 40.0
    inv: float = 30.0
    ev: float = 15.0

    @classmethod
    def parse(cls, text: str, option: str = "--rom") -> "Rom":
        parts = [p.strip() for p in str(text).split(",")]
        names = ("DF", "PF", "INV", "EV")
        if len(parts) != 4:
            raise BadInput(f"expected four comma-separated angles DF,PF,INV,EV in degrees (e.g. 20,40,30,15), "
                           f"got {text!r}", where=option)
        vals = []
        for name, p in zip(names, parts):
            try:
                v = float(p)
            except ValueError:
                raise BadInput(f"{name}: expected a number in degrees, got {p!r}", where=option) from None
            if not math.isfinite(v) or v <= 0:
                raise BadInput(f"{name}: expected a positive finite angle in degrees, got {p!r}", where=option)
            if v > 90:
                raise BadInput(f"{name} = {v:g} deg is beyond any ankle's range (max 90 deg)", where=option)
            vals.append(v)
        return cls(*vals)

    def joint_box_rad(self, nominal_deg, margin_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) bounds on (α, β) in radians for the nominal axes (signs from the clinical convention)."""
        s_df, s_inv = PatientModel(*nominal_deg).clinical_signs()
        a = sorted((s_df * (self.df - margin_deg), -s_df * (self.pf - margin_deg)))
        b = sorted((s_inv * (self.inv - margin_deg), -s_inv * (self.ev - margin_deg)))
        return np.radians([a[0], b[0]]), np.radians([a[1], b[1]])


# --- jerk-limited move times and the tour ----------------------------------------------------

def move_time(a_deg, b_deg, limits: RigLimits) -> float:
    """Duration (s) of the time-optimal jerk-limited rest-to-rest move a → b (ruckig, synchronised)."""
    a, b = np.asarray(a_deg, float), np.asarray(b_deg, float)
    if np.allclose(a, b, atol=1e-12):
        return 0.0
    inp = InputParameter(2)
    inp.current_position = list(a)
    inp.current_velocity = [0.0, 0.0]
    inp.current_acceleration = [0.0, 0.0]
    inp.target_position = list(b)
    inp.target_velocity = [0.0, 0.0]
    inp.target_acceleration = [0.0, 0.0]
    inp.max_velocity = list(limits.vmax)
    inp.max_acceleration = list(limits.amax)
    inp.max_jerk = list(limits.jmax)
    inp.synchronization = Synchronization.Time
    traj = _RTraj(2)
    res = Ruckig(2).calculate(inp, traj)
    if res not in (Result.Working, Result.Finished):
        raise SolverFailure(f"ruckig found no move from {tuple(a)} to {tuple(b)} deg ({res.name})")
    # the plan is sampled at the control rate: round up to whole periods as trajectories.moves does
    return math.ceil(float(traj.duration) / limits.dt - 1e-9) * limits.dt


def _time_matrix(pts: np.ndarray, limits: RigLimits) -> np.ndarray:
    n = len(pts)
    M = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            M[i, j] = M[j, i] = move_time(pts[i], pts[j], limits)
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


def schedule(poses_deg: np.ndarray, limits: RigLimits, settle_s: float = SETTLE_S,
             start_deg=(0.0, 0.0)) -> tuple[np.ndarray, float]:
    """Planned arrival time at each pose (s) and the total time including the return to neutral."""
    t = 0.0
    prev = np.asarray(start_deg, float)
    arrive = []
    for p in np.asarray(poses_deg, float):
        t += move_time(prev, p, limits)
        arrive.append(t)
        t += settle_s
        prev = p
    t += move_time(prev, start_deg, limits)
    return np.array(arrive), t


# --- feasibility ----------------------------------------------------------------------------

def _axes_rad(axes_deg) -> tuple[np.ndarray, np.ndarray]:
    tz, ty, pz, py = np.radians(axes_deg)
    return kin.axis_from_angles(tz, ty), kin.axis_from_angles(pz, py)


def _solve_pose(chain: ClosedChain, psi: float, theta: float) -> np.ndarray | None:
    """(α, β, φ) rad at one pose by continuation along a straight line from neutral (None if unreachable)."""
    chain.reset()
    try:
        for s in np.linspace(0.2, 1.0, 5):
            p = chain.solve(psi * s, theta * s)
    except ChainError:
        return None
    if p.conditioning < 0.05:
        return None
    return np.radians([p.alpha_deg, p.beta_deg, p.phi_deg])


def candidate_poses(prior_pts: np.ndarray, rom: Rom, limits: RigLimits, step_deg: float = 1.5,
                    range_margin_deg: float = RANGE_MARGIN_DEG, rom_margin_deg: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Grid of gimbal poses inside the rig range whose nominal joint angles are within the ROM and
    that every prior patient can reach. Returns poses (m, 2) deg and states (k, m, 3) rad."""
    lo = limits.lower_deg + range_margin_deg
    hi = limits.upper_deg - range_margin_deg
    ps = np.arange(math.ceil(lo[0] / step_deg) * step_deg, hi[0] + 1e-9, step_deg)
    ts = np.arange(math.ceil(lo[1] / step_deg) * step_deg, hi[1] + 1e-9, step_deg)
    chains = [ClosedChain(*_axes_rad(p)) for p in prior_pts]
    jlo, jhi = rom.joint_box_rad(prior_pts[0], rom_margin_deg)
    poses, states = [], []
    for psi in ps:
        for th in ts:
            st0 = _solve_pose(chains[0], psi, th)
            if st0 is None or np.any(st0[:2] < jlo) or np.any(st0[:2] > jhi):
                continue
            sts = [st0]
            for ch in chains[1:]:
                s = _solve_pose(ch, psi, th)
                if s is None:
                    break
                sts.append(s)
            if len(sts) != len(chains):
                continue
            poses.append((psi, th))
            states.append(sts)
    if not poses:
        raise SolverFailure("no gimbal pose is inside both the patient's ROM and the rig's range "
                            "(and reachable for the prior population of axes)")
    return np.array(poses), np.transpose(np.array(states), (1, 0, 2))


def _greedy(cand: np.ndarray, states: np.ndarray, prior_pts: np.ndarray, w: np.ndarray, n: int,
            enc: EncoderModel, F0: np.ndarray | None, min_spacing_deg: float,
            axis_weights: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Sequential A-optimal selection of n candidates (rank-3 updates), respecting the spacing."""
    k, m = len(prior_pts), len(cand)
    sig = np.radians(enc.sigma_deg())
    f = sample_information().map(m)
    Fi = np.empty((k, m, 4, 4))
    for j, ax in enumerate(prior_pts):
        meas = np.column_stack([np.radians(cand), states[j, :, 2]])
        Fm = np.asarray(f(np.radians(ax), states[j, :, :2].T, meas.T, sig))
        Fi[j] = Fm.reshape(4, m, 4).transpose(1, 0, 2)
    F = np.array([F0[j] if F0 is not None else 1e-6 * np.eye(4) for j in range(k)])
    axr = np.radians(prior_pts)
    wt = np.stack([np.ones(k), np.cos(axr[:, 0]) ** 2, np.ones(k), np.cos(axr[:, 2]) ** 2], axis=1)
    wt = wt * np.repeat(np.asarray(axis_weights, float), 2)[None, :]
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
                   axis_weights: tuple[float, float] = (1.0, 1.0)) -> PoseOptimum:
    """Refine the poses with Ipopt (see module docstring). ``prior_pts[0]`` carries the ROM constraint."""
    n, k = len(init_deg), len(prior_pts)
    sig = np.radians(enc.sigma_deg())
    P = ca.MX.sym("P", 2, n)
    Q = [ca.MX.sym(f"Q{j}", 3, n) for j in range(k)]
    # the closed chain for each prior patient at each pose
    ax_s, q_s, pose_s = ca.SX.sym("ax", 4), ca.SX.sym("q", 3), ca.SX.sym("pose", 2)
    T, S = kin.axis_from_angles(ax_s[0], ax_s[1]), kin.axis_from_angles(ax_s[2], ax_s[3])
    chain_res = kin.rotation_error(kin.platform_rotation(pose_s[0], pose_s[1], q_s[2]),
                                   kin.foot_rotation(T, S, q_s[0], q_s[1]))
    chain_f = ca.Function("chain", [ax_s, q_s, pose_s], [chain_res]).map(n)
    fsum = sample_information().map("fsum", "serial", n, [0, 3], [0])
    F4 = ca.SX.sym("F", 4, 4)
    C4 = ca.solve(F4, ca.SX.eye(4))
    vt, vs = axis_variances(C4, ax_s)
    var_f = ca.Function("axis_var", [F4, ax_s], [(axis_weights[0] * vt + axis_weights[1] * vs) * (180 / math.pi) ** 2])
    J = 0
    g, lbg, ubg = [], [], []
    for j in range(k):
        ax = ca.DM(np.radians(prior_pts[j]))
        meas = ca.vertcat(P, Q[j][2, :])
        F = fsum(ax, Q[j][0:2, :], meas, sig)
        if F0 is not None:
            F = F + ca.DM(F0[j])
        J = J + float(w[j]) * var_f(F, ax)
        g.append(ca.vec(chain_f(ax, Q[j], P)))
        lbg += [0.0] * (3 * n)
        ubg += [0.0] * (3 * n)
    # spacing between every pair of poses
    if min_spacing_deg > 0 and n > 1:
        ii, jj = np.triu_indices(n, 1)
        d = P[:, ii.tolist()] - P[:, jj.tolist()]
        g.append(ca.vec(ca.sum1(d * d)))
        lbg += [math.radians(min_spacing_deg) ** 2] * len(ii)
        ubg += [ca.inf] * len(ii)
    x = ca.vertcat(ca.vec(P), *[ca.vec(Qj) for Qj in Q])
    lbx = np.full(x.shape[0], -np.inf)
    ubx = np.full(x.shape[0], np.inf)
    lo = np.radians(limits.lower_deg + range_margin_deg)
    hi = np.radians(limits.upper_deg - range_margin_deg)
    lbx[0:2 * n] = np.tile(lo, n)
    ubx[0:2 * n] = np.tile(hi, n)
    jlo, jhi = rom.joint_box_rad(prior_pts[0], rom_margin_deg)
    off = 2 * n
    for j in range(k):
        blk = slice(off + 3 * n * j, off + 3 * n * (j + 1))
        lb = np.tile([-1.5, -1.5, -1.5], n)
        ub = np.tile([1.5, 1.5, 1.5], n)
        if j == 0:
            lb = np.tile([jlo[0], jlo[1], -1.5], n)
            ub = np.tile([jhi[0], jhi[1], 1.5], n)
        lbx[blk], ubx[blk] = lb, ub
    x0 = np.concatenate([np.radians(init_deg).reshape(-1)] + [init_states[j].reshape(-1) for j in range(k)])
    x0 = np.clip(x0, lbx, ubx)
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.max_iter": max_iter,
            "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 5,
            "ipopt.hessian_approximation": "limited-memory", "ipopt.mu_strategy": "adaptive"}
    solver = ca.nlpsol("design", "ipopt", {"x": x, "f": J, "g": ca.vertcat(*g)}, opts)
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
    """(prior-RMS bound, nominal bound, design objective in deg²) of the poses."""
    vt = vs = 0.0
    nom = None
    for j, (ax, wj) in enumerate(zip(prior_pts, w)):
        F = information(ax, poses, enc) + (F0[j] if F0 is not None else 0)
        C = np.linalg.inv(F)
        t2, s2 = axis_variances(C, np.radians(ax))
        if j == 0:
            nom = {"ttj": math.degrees(math.sqrt(t2)), "stj": math.degrees(math.sqrt(s2))}
        vt += wj * t2
        vs += wj * s2
    ws = float(np.sum(w))
    obj = math.degrees(math.degrees(axis_weights[0] * vt + axis_weights[1] * vs))
    return {"ttj": math.degrees(math.sqrt(vt / ws)), "stj": math.degrees(math.sqrt(vs / ws))}, nom, obj


def _prior_set(prior: AxisPrior, kind: str) -> tuple[np.ndarray, np.ndarray]:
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
           axis_weights: tuple[float, float] = (1.0, 1.0)) -> Design:
    """Choose and order the poses of a stop-and-go acquisition that fits ``duration_s``.

    ``F0`` (k, 4, 4): information already gathered, per prior point (sequential design).
    """
    rom = rom or Rom()
    limits = limits or RigLimits()
    enc = encoders or EncoderModel.paper()
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise BadInput(f"expected a positive duration in seconds, got {duration_s:g}", where="--duration-s")
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise BadInput(f"expected a settle time >= 0 s, got {settle_s:g}", where="--settle-s")
    t_start = time.perf_counter()
    pts, w = _prior_set(prior, prior_kind)
    cand, cstates = candidate_poses(pts, rom, limits, step_deg=min(1.5, max(min_spacing_deg, 0.5)),
                                    range_margin_deg=range_margin_deg, rom_margin_deg=rom_margin_deg)
    # how many poses fit: size with the (fast) greedy design, then refine that many with Ipopt
    typical = move_time((0, 0), (3 * max(min_spacing_deg, 1.0), 0), limits) + settle_s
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
        opt = optimise_poses(cand[sel], cstates[:, sel], pts, w, rom, limits, enc, F0=F0,
                             min_spacing_deg=min_spacing_deg, range_margin_deg=range_margin_deg,
                             rom_margin_deg=rom_margin_deg, axis_weights=axis_weights)
        tried.append({"n": n, "stage": "ipopt", "status": opt.status, "solve_time_s": round(opt.solve_time_s, 2)})
        if math.isfinite(opt.objective_deg2):
            ref = opt.poses_deg
            # the refined poses may lie further apart: drop the least useful ones until the tour fits
            while True:
                ref_o = ref[order_tour(ref, limits, start_deg)]
                total = schedule(ref_o, limits, settle_s, start_deg)[1]
                if total <= duration_s + 1e-9 or len(ref) <= 4:
                    break
                costs = [_evaluate(np.delete(ref, i, axis=0), pts, w, enc, F0, axis_weights)[2] for i in range(len(ref))]
                ref = np.delete(ref, int(np.argmin(costs)), axis=0)
            greedy_cost = _evaluate(poses, pts, w, enc, F0, axis_weights)[2]
            if total <= duration_s + 1e-9 and _evaluate(ref_o, pts, w, enc, F0, axis_weights)[2] <= greedy_cost:
                poses, status = ref_o, opt.status
    arrive, total = schedule(poses, limits, settle_s, start_deg)
    best = (poses, arrive, total, status)
    poses, arrive, total, status = best
    exp, nom, _ = _evaluate(poses, pts, w, enc, F0, axis_weights)
    chain = ClosedChain(*_axes_rad(pts[0]))
    st = np.array([[p.alpha_deg, p.beta_deg] for p in chain.solve_path(poses[:, 0], poses[:, 1])])
    return Design(poses, arrive, total, exp, nom,
                  {"alpha": (float(st[:, 0].min()), float(st[:, 0].max())),
                   "beta": (float(st[:, 1].min()), float(st[:, 1].max()))},
                  {"tried": tried, "status": status, "n_candidates": len(cand), "prior_points": pts.tolist(),
                   "prior_weights": w.tolist(), "settle_s": settle_s, "solve_time_s": time.perf_counter() - t_start,
                   "rom_deg": [rom.df, rom.pf, rom.inv, rom.ev], "min_spacing_deg": min_spacing_deg})


def write_pattern_csv(d: Design, path: str | Path, header_comments: list[str] | None = None) -> Path:
    """``psi_deg, theta_deg, t_s`` (planned arrival time), readable by :func:`hil.patterns.parse_pattern`."""
    path = Path(path)
    with open(path, "w", newline="") as f:
        for c in header_comments or []:
            f.write(f"# {c}\n")
        wr = csv.writer(f)
        wr.writerow(["psi_deg", "theta_deg", "t_s"])
        for (p, t), ts in zip(d.poses_deg, d.arrival_s):
            wr.writerow([f"{p:.4f}", f"{t:.4f}", f"{ts:.3f}"])
    return path


# --- patterns at a given acquisition time (for comparisons) -----------------------------------

def fill_duration(pattern_deg: np.ndarray, limits: RigLimits, duration_s: float, settle_s: float = SETTLE_S,
                  start_deg=(0.0, 0.0)) -> np.ndarray:
    """Repeat ``pattern_deg`` (a serpentine; every other pass reversed) as often as fits in the time."""
    pat = np.asarray(pattern_deg, float)
    out = np.empty((0, 2))
    k = 0
    while True:
        nxt = np.vstack([out, pat if k % 2 == 0 else pat[::-1]])
        _, total = schedule(nxt, limits, settle_s, start_deg)
        if total > duration_s:
            break
        out = nxt
        k += 1
    if len(out) == 0:  # not even one pass: truncate
        for m in range(len(pat), 0, -1):
            if schedule(pat[:m], limits, settle_s, start_deg)[1] <= duration_s:
                return pat[:m]
    return out


def largest_grid(amp_deg: float, limits: RigLimits, duration_s: float, settle_s: float = SETTLE_S) -> np.ndarray:
    """The finest N×N serpentine grid over ±amp whose stop-and-go tour fits the time."""
    from hil.patterns import grid_pattern

    best = grid_pattern(amp_deg, 2)
    for m in range(2, 40):
        g = grid_pattern(amp_deg, m)
        if schedule(g, limits, settle_s)[1] > duration_s:
            break
        best = g
    return best
