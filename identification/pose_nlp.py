"""The design NLP: Ipopt refines the greedy poses of an excitation design.

min over the poses of Σ_k w_k·(sd_T,k² + sd_S,k²) (the prior-weighted Cramér-Rao bound, sd² from
F_k⁻¹, F_k = F₀,k + Σ_i F(axes_k, pose_i)), with each prior point's joint angles and platform yaw
(α_ki, β_ki, φ_ki) as decision variables tied to the pose by the closed-chain equation
``R(T_k,α)R(S_k,β) = Rz(ψ)Rx(θ)Ry(φ)``, the ROM on the joint angles of the prior points it is
imposed on, the rig's range, a minimum spacing, and a trust region around the greedy start.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from casadi.tools import entry, struct_symMX, struct_symSX

from ankle_ocp import kinematics as kin
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.limits import RigLimits
from ankle_ocp.rom import Rom
from identification.design_options import MIN_SPACING_DEG, RANGE_MARGIN_DEG, TRUST_DEG
from identification.layout import layout
from identification.fisher import (axis_variances, pose_signs, rest_prior_information, sample_information,
                                   sample_information_rest, shared_size)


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


@dataclass
class PoseOptimum:
    poses_deg: np.ndarray
    states: np.ndarray          # (k, n, 3) rad
    objective_deg2: float
    status: str
    solve_time_s: float


def decision_entries(n: int, k: int) -> list:
    """The refinement's unknowns: ``poses`` (2 × n: ψ_i, θ_i) and, per prior point j, the chain's
    ``states`` (3 × n: α, β, φ at each pose)."""
    return [entry("poses", shape=(2, n)), entry("states", shape=(3, n), repeat=k)]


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
    entries = decision_entries(n, k)
    X, Xs = struct_symMX(entries), struct_symSX(entries)  # the same variables in SX for the constraints (sparse SX Jacobian)
    lay = layout(decision_entries, n, k)
    xm, xs = X.cat, Xs.cat
    P, Q = X["poses"], [X["states", j] for j in range(k)]
    Ps, Qs = Xs["poses"], [Xs["states", j] for j in range(k)]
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
    lbx = np.full(lay.size, -np.inf)
    ubx = np.full(lay.size, np.inf)
    lo = np.radians(limits.lower_deg + range_margin_deg)
    hi = np.radians(limits.upper_deg - range_margin_deg)
    poses = lay["poses"]
    lbx[poses] = np.tile(lo, n)
    ubx[poses] = np.tile(hi, n)
    if trust_deg is not None:  # each pose moves at most trust_deg per gimbal from its initial guess
        p0 = np.radians(np.asarray(init_deg, float)).reshape(-1)
        lbx[poses] = np.maximum(lbx[poses], p0 - math.radians(trust_deg))
        ubx[poses] = np.minimum(ubx[poses], p0 + math.radians(trust_deg))
    for j in range(k):
        blk = lay["states", j]
        lb = np.tile([-1.5, -1.5, -1.5], n)
        ub = np.tile([1.5, 1.5, 1.5], n)
        if j == 0 or rom_on == "all":
            jlo, jhi = rom.joint_box_rad(prior_pts[j], rom_margin_deg)
            lb = np.tile([jlo[0], jlo[1], -1.5], n)
            ub = np.tile([jhi[0], jhi[1], 1.5], n)
        lbx[blk], ubx[blk] = lb, ub
    x0 = np.empty(lay.size)
    x0[poses] = np.radians(init_deg).reshape(-1)
    for j in range(k):
        x0[lay["states", j]] = init_states[j].reshape(-1)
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
    found = np.degrees(xs[poses].reshape(n, 2))
    states = np.array([xs[lay["states", j]].reshape(n, 3) for j in range(k)])
    gv = np.asarray(sol["g"]).ravel()
    n_chain = 3 * n * k                   # the chain constraints come first, 3 per pose and prior point
    viol = max(float(np.max(np.abs(gv[:n_chain]))) if k else 0.0,
               float(np.max(np.r_[0.0, np.asarray(lbg[n_chain:]) - gv[n_chain:]])))
    ok = status in ("Solve_Succeeded", "Solved_To_Acceptable_Level") or (viol < 1e-8 and status == "Maximum_Iterations_Exceeded")
    if not ok:
        return PoseOptimum(init_deg, init_states, math.inf, status, dt)
    return PoseOptimum(found, states, float(sol["f"]), status, dt)
