"""The identification NLP: one CasADi problem over all samples, solved by Ipopt.

Named decision variables (:func:`decision_entries`, CasADi's ``casadi.tools`` structures):
``axes`` = (θz, θy, φz, φy), ``q`` = (α_i, β_i) per sample (one column each), and with positions
``lengths`` = (ab, bc, cP), ``aux`` = (l1, l2); the parameters likewise (:func:`parameter_entries`).
The symbolic side is ``struct_symMX`` of these entries, the numeric side their index ranges
(:class:`NlpLayout`, :func:`parameter_span`: :mod:`identification.layout`). The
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
from casadi.tools import entry, struct_MX, struct_symMX

from identification.axes_estimate import platform_rotations
from identification.layout import layout
from identification.residuals import sample_gradient, sample_hessian, sample_objective, whitening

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


def decision_entries(n: int, positions: bool) -> list:
    """The decision variables by name: ``axes`` (4), ``q`` (2 × n: α_i, β_i in column i), and with
    positions ``lengths`` (9: ab, bc, cP) and ``aux`` (2: l1, l2)."""
    entries = [entry("axes", shape=4), entry("q", shape=(2, n))]
    if positions:
        entries += [entry("lengths", shape=9), entry("aux", shape=2)]
    return entries


def parameter_entries(n: int) -> list:
    """The parameters by name: ``meas`` (3 × n, rad), ``sigma`` (3), ``heel`` (3 × n, mm),
    ``sigma_p``, ``d``, and ``data`` (21 × n: each sample's ``[vec R_P, vec W, P]``)."""
    return [entry("meas", shape=(3, n)), entry("sigma", shape=3), entry("heel", shape=(3, n)),
            entry("sigma_p"), entry("d"), entry("data", shape=(21, n))]


@dataclass(frozen=True)
class NlpLayout:
    """Where each unknown lives in the decision vector: the index ranges of :func:`decision_entries`."""

    n: int
    positions: bool

    @property
    def _lay(self):
        return layout(decision_entries, self.n, self.positions)

    @property
    def n_x(self) -> int:
        return self._lay.size

    def axes(self) -> slice:
        return self._lay["axes"]

    def joint(self) -> slice:
        return self._lay["q"]

    def lengths(self) -> slice:
        return self._lay["lengths"]

    def aux(self) -> slice:
        return self._lay["aux"]


def decision_struct(n: int, positions: bool):
    """The decision variables (:func:`decision_entries`) as a ``struct_symMX``; its ``.cat`` is
    the vector x, laid out as :class:`NlpLayout`."""
    return struct_symMX(decision_entries(n, positions))


def parameter_struct(n: int):
    """The parameters (:func:`parameter_entries`) as a ``struct_symMX``, laid out as the vector of
    :func:`pack_parameters`."""
    return struct_symMX(parameter_entries(n))


def parameter_span(n: int, name: str) -> slice:
    """Where the parameter ``name`` lives in the packed vector of n samples."""
    return layout(parameter_entries, n)[name]


def sample_data(p: np.ndarray, n: int) -> np.ndarray:
    """The per-sample data block (21, n) of a packed parameter vector (:func:`pack_parameters`)."""
    return np.asarray(p[parameter_span(n, "data")]).reshape(n, 21).T


def shared_indices(lay: NlpLayout) -> list[int]:
    """Indices in x of the shared unknowns s (axes, then ab, bc, cP with positions)."""
    idx = list(range(4))
    if lay.positions:
        idx += list(range(lay.lengths().start, lay.lengths().stop))
    return idx


def _structured_hessian(lay: NlpLayout, lam_f: ca.MX, Hss_all: ca.MX, Hsq_all: ca.MX, Hqq_all: ca.MX,
                        Hg_tail: ca.MX | None) -> ca.MX:
    """Upper triangle of the block-arrow Hessian of the Lagrangian, assembled from per-sample blocks.

    Shared×shared = Σ_i H_ss,i (+ the constraints' Hessian on ab, bc, cP, l1, l2), shared×own =
    [H_sq,1 … H_sq,n], own×own = blockdiag(H_qq,i). Built once as an MX with a fixed sparsity, so
    each Ipopt iteration costs one mapped evaluation of the small per-sample Hessians.
    """
    n = lay.n
    s_idx = shared_indices(lay)
    k = len(s_idx)
    e_idx = s_idx + (list(range(lay.aux().start, lay.aux().stop)) if lay.positions else [])
    ke = len(e_idx)
    Hss = ca.reshape(ca.sum2(ca.reshape(Hss_all, k * k, n)), k, k)
    He = ca.MX(ke, ke)
    He[:k, :k] = lam_f * Hss
    if Hg_tail is not None:  # constraints act on (ab, bc, cP, l1, l2) = e[4:]
        He[4:, 4:] = He[4:, 4:] + Hg_tail
    rows, cols, picks = [], [], []
    for j in range(ke):
        for i in range(j + 1):
            rows.append(e_idx[i]); cols.append(e_idx[j]); picks.append(i + ke * j)
    vals = [ca.vec(He)[picks]]
    # shared × own, in the column-major order of Hsq_all (k × 2n): entry r + k·c
    a = np.asarray(s_idx)[None, :]
    q = lay.joint()
    b = np.arange(q.start, q.stop)[:, None]
    rows_sq, cols_sq = np.minimum(a, b).ravel(), np.maximum(a, b).ravel()
    vals.append(lam_f * ca.vec(Hsq_all))
    # own × own: the upper triangle (0,0), (0,1), (1,1) of each sample's 2×2 block
    base = q.start + 2 * np.arange(n)[:, None]
    rows_qq = (base + np.array([0, 0, 1])).ravel()
    cols_qq = (base + np.array([0, 1, 1])).ravel()
    qq_picks = (4 * np.arange(n)[:, None] + np.array([0, 2, 3])).ravel()
    vals.append(lam_f * ca.vec(Hqq_all)[qq_picks.tolist()])
    rows = np.concatenate([rows, rows_sq, rows_qq]).astype(np.int64).tolist()
    cols = np.concatenate([cols, cols_sq, cols_qq]).astype(np.int64).tolist()
    sp, mapping = ca.Sparsity.triplet(lay.n_x, lay.n_x, rows, cols, False)
    return ca.MX(sp, ca.vertcat(*vals)[mapping])


@lru_cache(maxsize=32)
def build_solver(n: int, positions: bool, estimator: str, constrained: bool = True) -> tuple[ca.Function, NlpLayout]:
    """The Ipopt solver for n samples (cached: later solves of the same size reuse it).

    Parameters: :func:`parameter_struct`. The per-sample objective
    terms and their exact Hessian blocks are mapped over the samples; Ipopt gets the assembled
    block-arrow Hessian through the ``hess_lag`` option, so the cost of building and of each
    iteration is linear in n.
    """
    lay = NlpLayout(n, positions)
    X, P = decision_struct(n, positions), parameter_struct(n)
    x, p = X.cat, P.cat
    d = P["d"]
    D = P["data"] if positions else P["data"][0:18, :]  # per-sample data [R_P, W, P]
    Q = X["q"]
    s = ca.vertcat(X["axes"], X["lengths"]) if positions else X["axes"]
    w = P["sigma_p"]
    f = ca.sum2(sample_objective(estimator, positions).map(n, "serial")(s, Q, D, w))
    gs_all, gq_all = sample_gradient(estimator, positions).map(n, "serial")(s, Q, D, w)
    g, lbg, ubg = [], [], []
    if positions:
        l12 = X["aux"]
        f = f + CHAIN_LENGTH_WEIGHT * (l12[0] + l12[1])
        bc, cP = X["lengths"][3:6], X["lengths"][6:9]
        g += [ca.sumsqr(bc) - l12[0] ** 2, ca.sumsqr(cP) - l12[1] ** 2]
        lbg += [-ca.inf, -ca.inf]
        ubg += [0.0, 0.0]
        if constrained:
            g.append(l12[0] + l12[1] - d)
            lbg.append(-ca.inf)
            ubg.append(0.0)
    gv = ca.vertcat(*g) if g else ca.MX(0, 1)
    # exact gradient assembled from the per-sample gradients, entry by entry
    gs = ca.sum2(gs_all)
    parts = [entry("axes", expr=gs[0:4]), entry("q", expr=gq_all)]
    if positions:
        parts += [entry("lengths", expr=gs[4:13]), entry("aux", expr=CHAIN_LENGTH_WEIGHT * ca.DM.ones(2))]
    grad = struct_MX(parts).cat
    grad_f = ca.Function("grad_f", [x, p], [f, grad], ["x", "p"], ["f", "grad_f_x"])
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", gv.numel())
    Hss_all, Hsq_all, Hqq_all = sample_hessian(estimator, positions).map(n, "serial")(s, Q, D, w)
    Hg_tail = None
    if positions:
        Ls, ls, lg = ca.MX.sym("L", 9), ca.MX.sym("l", 2), ca.MX.sym("lam_g", gv.numel())
        gs = [ca.sumsqr(Ls[3:6]) - ls[0] ** 2, ca.sumsqr(Ls[6:9]) - ls[1] ** 2] + ([ls[0] + ls[1]] if constrained else [])
        hg = ca.Function("hess_g", [Ls, ls, lg], [ca.hessian(ca.dot(lg, ca.vertcat(*gs)), ca.vertcat(Ls, ls))[0]])
        Hg_tail = hg(X["lengths"], X["aux"], lam_g)
    H = _structured_hessian(lay, lam_f, Hss_all, Hsq_all, Hqq_all, Hg_tail)
    hess_lag = ca.Function("hess_lag", [x, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    nlp = {"x": x, "p": p, "f": f, "g": gv}
    opts = dict(IPOPT_OPTIONS)
    opts["hess_lag"] = hess_lag
    opts["grad_f"] = grad_f
    solver = ca.nlpsol(f"identify_{n}_{int(positions)}_{estimator}_{int(constrained)}", "ipopt", nlp, opts)
    solver._lbg, solver._ubg = lbg, ubg  # type: ignore[attr-defined]
    return solver, lay


def bounds(lay: NlpLayout) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds: axis elevations within ±90°, joint angles within ±90°, lengths free, l ≥ 0."""
    lbx = np.full(lay.n_x, -np.inf)
    ubx = np.full(lay.n_x, np.inf)
    lbx[lay.axes()][[0, 2]] = -np.pi / 2      # the elevations θz, φz
    ubx[lay.axes()][[0, 2]] = np.pi / 2
    lbx[lay.joint()] = -np.pi / 2
    ubx[lay.joint()] = np.pi / 2
    if lay.positions:
        lbx[lay.aux()] = 0.0
    return lbx, ubx


def parameter_size(n: int) -> int:
    return layout(parameter_entries, n).size


def pack_parameters(meas_rad: np.ndarray, sigma_rad: np.ndarray, heel_mm: np.ndarray | None,
                    sigma_p_mm: float, d_mm: float, estimator: str = "ml") -> np.ndarray:
    """Parameter vector: raw data first (``[meas (3n), σ (3), P (3n), σ_P, d]``), then each
    sample's precomputed data ``[vec R_P, vec W, P]`` (see :mod:`identification.residuals`)."""
    n = meas_rad.shape[0]
    P = heel_mm if heel_mm is not None else np.zeros((n, 3))
    Rp = platform_rotations(meas_rad)  # (n, 3, 3)
    W = whitening(meas_rad, sigma_rad, estimator)
    per = np.concatenate([Rp.transpose(0, 2, 1).reshape(n, 9), W.transpose(0, 2, 1).reshape(n, 9), P], axis=1)  # column-major vec
    lay = layout(parameter_entries, n)
    p = np.empty(lay.size)
    for name, value in (("meas", meas_rad), ("sigma", sigma_rad), ("heel", P), ("sigma_p", sigma_p_mm), ("d", d_mm),
                        ("data", per)):
        p[lay[name]] = np.ravel(value)      # (n, k) row by row: the column-major vec of the (k, n) entry
    return p
