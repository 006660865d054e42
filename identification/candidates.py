"""The design's candidate poses and its greedy (sequential A-optimal) selection among them.

The candidates are a grid of gimbal poses inside the rig's range that every prior point can reach
(the closed chain solved for the whole grid at once, :func:`ankle_ocp.chain.solve_chains`) and
whose joint angles are inside the ROM for the prior points it is imposed on. The greedy selection
adds, one at a time, the candidate that lowers the weighted axis variance of the prior the most
(rank-3 information updates), keeping a minimum spacing; it is the Ipopt refinement's start.
"""
from __future__ import annotations

import math

import numpy as np

from ankle_ocp.chain import ChainModel, solve_chains
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.errors import SolverFailure
from ankle_ocp.limits import RigLimits
from ankle_ocp.rom import Rom
from identification.design_options import RANGE_MARGIN_DEG
from identification.fisher import pose_signs, rest_prior_information, sample_information, sample_information_rest, shared_size


def chain_of(axes_deg) -> ChainModel:
    """The closed chain of rig-frame axis angles (θz, θy, φz, φy) in degrees."""
    return ChainModel.from_angles(np.radians(axes_deg))


def chain_states(axes_deg, poses_deg: np.ndarray, min_conditioning: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """(α, β, φ) rad and reachability at each pose for one patient (:func:`ankle_ocp.chain.solve_chains`)."""
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    return solve_chains(chain_of(axes_deg), P[:, 0], P[:, 1], min_conditioning=min_conditioning)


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
        st, ok = chain_states(p, grid)
        keep &= ok
        if j == 0 or rom_on == "all":
            jlo, jhi = rom.joint_box_rad(p, rom_margin_deg)
            keep &= np.all(st[:, :2] >= jlo, axis=1) & np.all(st[:, :2] <= jhi, axis=1)
        states.append(st)
    if not keep.any():
        raise SolverFailure("no gimbal pose is inside both the patient's ROM and the rig's range "
                            "(and reachable for the prior population of axes)")
    return grid[keep], np.array(states)[:, keep]


def greedy_select(cand: np.ndarray, states: np.ndarray, prior_pts: np.ndarray, w: np.ndarray, n: int,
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
