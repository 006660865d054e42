"""A closed-form first estimate of both axes from the measured rotations, needing no start.

Each sample's platform orientation ``R_i = Rz(ψ)Rx(θ)Ry(φ)`` is known exactly from the readings
and equals ``R(T, α_i)·R(S, β_i)``. Since ``R(S, β)`` fixes S and ``R(T, α)`` preserves the
component along T, ``Tᵀ R_i S = Tᵀ S`` for every sample, whatever α_i, β_i: ``⟨T Sᵀ, R_i − I⟩ = 0``,
one linear equation per sample in the nine entries of the rank-one matrix ``M = T Sᵀ``. The right
singular vector of the stacked ``vec(R_i − I)`` with the smallest singular value estimates M, and
its best rank-one factor gives T and S (each up to sign: an axis is a line). The fit then starts
from this estimate, so finding the global optimum does not depend on a start lying in its basin.
"""
from __future__ import annotations

import numpy as np


def platform_rotations(meas_rad: np.ndarray) -> np.ndarray:
    """(n, 3, 3) ``Rz(ψ)·Rx(θ)·Ry(φ)`` of each row (ψ, θ, φ) in radians, vectorised."""
    m = np.asarray(meas_rad, float)
    cp, sp = np.cos(m[:, 0]), np.sin(m[:, 0])
    ct, st = np.cos(m[:, 1]), np.sin(m[:, 1])
    cf, sf = np.cos(m[:, 2]), np.sin(m[:, 2])
    R = np.empty((len(m), 3, 3))
    R[:, 0, 0] = cp * cf - sp * st * sf
    R[:, 0, 1] = -sp * ct
    R[:, 0, 2] = cp * sf + sp * st * cf
    R[:, 1, 0] = sp * cf + cp * st * sf
    R[:, 1, 1] = cp * ct
    R[:, 1, 2] = sp * sf - cp * st * cf
    R[:, 2, 0] = -ct * sf
    R[:, 2, 1] = st
    R[:, 2, 2] = ct * cf
    return R


def axis_rotations(u: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations by ``angle`` (n,) about the unit axis ``u`` (Rodrigues), vectorised."""
    u = np.asarray(u, float)
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    a = np.asarray(angle, float)[:, None, None]
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)


def rotation_errors(R_measured: np.ndarray, R_model: np.ndarray) -> np.ndarray:
    """(n, 3) small-angle error vectors of ``R_measured·R_modelᵀ`` (as ``kinematics.rotation_error``)."""
    E = R_measured @ np.swapaxes(R_model, 1, 2)
    return 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], axis=1)


#: screening grid (deg, right-foot frame): the observed anatomical ranges (Inman 1976 for the TTJ,
#: Isman & Inman 1969 for the STJ) with a wide margin; the refinement below leaves the grid freely
TTJ_GRID_DEG = ((-30.0, 40.0), (50.0, 110.0))
STJ_GRID_DEG = ((0.0, 85.0), (-25.0, 75.0))
GRID_POINTS = 10


def _axes(z: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(z) * np.cos(y), np.sin(z), -np.cos(z) * np.sin(y)], -1)


def _grid(ranges, side: str) -> tuple[np.ndarray, np.ndarray]:
    (z0, z1), (y0, y1) = ranges
    z, y = np.meshgrid(np.radians(np.linspace(z0, z1, GRID_POINTS)), np.radians(np.linspace(y0, y1, GRID_POINTS)),
                       indexing="ij")
    z, y = z.ravel(), y.ravel()
    if side == "left":  # mirrored into the rig frame: Z -> -Z, i.e. y -> -y
        y = -y
    return _axes(z, y), np.column_stack([z, y])


def _constraint(p: np.ndarray, D: np.ndarray) -> np.ndarray:
    return np.einsum("i,nij,j->n", _axes(p[0], p[1]), D, _axes(p[2], p[3]))


def _refine(p: np.ndarray, D: np.ndarray, iterations: int = 30) -> tuple[np.ndarray, float]:
    """Levenberg-Marquardt on the four angles (forward-difference Jacobian; four unknowns)."""
    r = _constraint(p, D)
    f, lam = float(r @ r), 1e-3
    for _ in range(iterations):
        J = np.column_stack([(_constraint(p + h, D) - r) / 1e-7 for h in np.eye(4) * 1e-7])
        H, g = J.T @ J, J.T @ r
        while True:
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -g)
            rn = _constraint(p + step, D)
            fn = float(rn @ rn)
            if fn < f or lam > 1e8:
                break
            lam *= 10
        if fn >= f:
            break
        p, r, lam = p + step, rn, max(lam / 10, 1e-9)
        done = f - fn < 1e-12 * max(f, 1e-300)
        f = fn
        if done or np.max(np.abs(step)) < 1e-10:
            break
    return p, f


def algebraic_axes(meas_rad: np.ndarray, side: str = "right", candidates: int = 3) -> np.ndarray:
    """Rig-frame axis angles (θz, θy, φz, φy), radians, minimising Σ (Tᵀ(R_i − I)S)².

    The pairs of a grid over the anatomical ranges (with margin) are screened at once, the best
    ``candidates`` distinct ones refined, and the lowest kept (module docstring). Deterministic."""
    D = platform_rotations(meas_rad) - np.eye(3)
    Tg, ta = _grid(TTJ_GRID_DEG, side)
    Sg, sa = _grid(STJ_GRID_DEG, side)
    X = np.einsum("ti,nij->tnj", Tg, D)
    cost = np.einsum("tnj,sj->tsn", X, Sg)
    cost = np.einsum("tsn,tsn->ts", cost, cost)
    order = np.argsort(cost, axis=None)
    picked: list[np.ndarray] = []
    for flat in order:
        i, j = np.unravel_index(flat, cost.shape)
        p = np.r_[ta[i], sa[j]]
        if all(np.max(np.abs(p - q)) > np.radians(15.0) for q in picked):
            picked.append(p)
        if len(picked) == candidates:
            break
    best = min((_refine(p, D) for p in picked), key=lambda c: c[1])[0]
    T, S = _axes(best[0], best[1]), _axes(best[2], best[3])
    out = []
    for u, ranges in ((T, TTJ_GRID_DEG), (S, STJ_GRID_DEG)):
        mid = np.radians([sum(r) / 2 for r in ranges])
        u = u / np.linalg.norm(u)
        if float(u @ _axes(mid[0], -mid[1] if side == "left" else mid[1])) < 0:  # the line's sign nearest the range
            u = -u
        out += [float(np.arcsin(np.clip(u[1], -1, 1))), float(np.arctan2(-u[2], u[0]))]
    return np.array(out)
