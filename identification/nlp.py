"""The identification NLP: one CasADi problem over all samples, solved by Ipopt.

Decision variables ``x = [θz, θy, φz, φy, α_1, β_1, …, α_n, β_n (, ab, bc, cP, l1, l2)]``. The
four axis angles are shared by every sample, which is why the samples must be fitted together
(paper §2-1). The per-sample terms come from :mod:`identification.residuals` through
``Function.map``, so building the problem costs the same for 16 or 10,000 samples and Ipopt sees
a block-arrow sparse Hessian.

Position constraint ``L1 + L2 ≤ d`` (L1 = ‖bc‖, L2 = ‖cP‖) is written smoothly with auxiliary
lengths: ``‖bc‖² ≤ l1²``, ``‖cP‖² ≤ l2²``, ``l1, l2 ≥ 0``, ``l1 + l2 ≤ d``. Each hinge point can
slide along its own axis without changing any heel position; a tiny cost ``ε(l1 + l2)`` picks the
shortest chain consistent with the data, so the reported points are well defined (and the bound d
only has to admit them).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from identification.residuals import position_residual, rotation_objective

#: weight of the chain-length regulariser (objective units are ½χ², lengths in mm)
CHAIN_LENGTH_WEIGHT = 1e-6

IPOPT_OPTIONS = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-10,
    "ipopt.acceptable_tol": 1e-8,
    "ipopt.max_iter": 300,
    "ipopt.mu_strategy": "adaptive",
}


@dataclass(frozen=True)
class NlpLayout:
    """Where each unknown lives in the decision vector."""

    n: int
    positions: bool

    @property
    def n_x(self) -> int:
        return 4 + 2 * self.n + (11 if self.positions else 0)

    def axes(self) -> slice:
        return slice(0, 4)

    def joint(self) -> slice:
        return slice(4, 4 + 2 * self.n)

    def lengths(self) -> slice:
        return slice(4 + 2 * self.n, 4 + 2 * self.n + 9)

    def aux(self) -> slice:
        return slice(4 + 2 * self.n + 9, 4 + 2 * self.n + 11)


@lru_cache(maxsize=32)
def build_solver(n: int, positions: bool, estimator: str, constrained: bool = True) -> tuple[ca.Function, NlpLayout]:
    """The Ipopt solver for n samples (cached: later solves of the same size reuse it).

    Parameters ``p = [meas (3n), sigma (3), P_meas (3n), sigma_p, d]``.
    """
    lay = NlpLayout(n, positions)
    x = ca.MX.sym("x", lay.n_x)
    p = ca.MX.sym("p", 3 * n + 3 + 3 * n + 2)
    meas = ca.reshape(p[0:3 * n], 3, n)
    sig = p[3 * n:3 * n + 3]
    P_meas = ca.reshape(p[3 * n + 3:6 * n + 3], 3, n)
    sig_p = p[6 * n + 3]
    d = p[6 * n + 4]
    ax = x[lay.axes()]
    q = ca.reshape(x[lay.joint()], 2, n)
    f = ca.sum2(rotation_objective(estimator).map(n, "serial")(ax, q, meas, sig))
    g, lbg, ubg = [], [], []
    if positions:
        L = x[lay.lengths()]
        l12 = x[lay.aux()]
        r = position_residual().map(n, "serial")(ax, q, L, P_meas, sig_p)
        f = f + 0.5 * ca.sumsqr(r) + CHAIN_LENGTH_WEIGHT * (l12[0] + l12[1])
        bc, cP = L[3:6], L[6:9]
        g += [ca.sumsqr(bc) - l12[0] ** 2, ca.sumsqr(cP) - l12[1] ** 2]
        lbg += [-ca.inf, -ca.inf]
        ubg += [0.0, 0.0]
        if constrained:
            g.append(l12[0] + l12[1] - d)
            lbg.append(-ca.inf)
            ubg.append(0.0)
    nlp = {"x": x, "p": p, "f": f}
    if g:
        nlp["g"] = ca.vertcat(*g)
    solver = ca.nlpsol(f"identify_{n}_{int(positions)}_{estimator}_{int(constrained)}", "ipopt", nlp, IPOPT_OPTIONS)
    solver._lbg, solver._ubg = lbg, ubg  # type: ignore[attr-defined]
    return solver, lay


def bounds(lay: NlpLayout) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds: axis elevations within ±90°, joint angles within ±90°, lengths free, l ≥ 0."""
    lbx = np.full(lay.n_x, -np.inf)
    ubx = np.full(lay.n_x, np.inf)
    lbx[0] = lbx[2] = -np.pi / 2
    ubx[0] = ubx[2] = np.pi / 2
    lbx[lay.joint()] = -np.pi / 2
    ubx[lay.joint()] = np.pi / 2
    if lay.positions:
        lbx[lay.aux()] = 0.0
    return lbx, ubx


def pack_parameters(meas_rad: np.ndarray, sigma_rad: np.ndarray, heel_mm: np.ndarray | None,
                    sigma_p_mm: float, d_mm: float) -> np.ndarray:
    n = meas_rad.shape[0]
    P = heel_mm if heel_mm is not None else np.zeros((n, 3))
    return np.concatenate([meas_rad.reshape(-1), sigma_rad, P.reshape(-1), [sigma_p_mm, d_mm]])
