"""Fisher information and Cramér-Rao bound of the axis directions for a set of gimbal poses.

Measurement model (:class:`ankle_ocp.encoders.EncoderModel`): at pose i the rig reads ψ_i, θ_i, φ_i,
each with an independent error of standard deviation σ_ψ, σ_θ, σ_φ (quantisation step/√12 ⊕
Gaussian noise ⊕ half the backlash, :meth:`EncoderModel.sigma_deg`). The whitened ML residual of
:func:`identification.residuals.rotation_residual` (``ml``) maps the rotation error back to those
three readings, so at the true parameters the Fisher information of one sample is ``JᵢᵀJᵢ`` with
``Jᵢ = ∂rᵢ/∂(axes, αᵢ, βᵢ)`` (3×6).

Each sample brings its own nuisance unknowns αᵢ, βᵢ, so the information about the four axis
angles is the sum of per-sample Schur complements (exact marginalisation of a block-arrow
information matrix)::

    Fᵢ = AᵢᵀAᵢ − AᵢᵀBᵢ (BᵢᵀBᵢ)⁻¹ BᵢᵀAᵢ,     Aᵢ = ∂rᵢ/∂axes (3×4),  Bᵢ = ∂rᵢ/∂(αᵢ,βᵢ) (3×2)
    F = Σᵢ Fᵢ,   Cov(axes) ≥ F⁻¹

The axis-direction error (RMS angle between true and estimated axis, what reference-values.md
tabulates) is ``sd_T² = C₀₀ + cos²θz·C₁₁`` (tangent plane of T), likewise for S. The same
symbolic :func:`sample_information` is used numerically here and inside the design NLP
(:mod:`identification.design`), where the poses are decision variables.

**Servo rest (``EncoderModel.rest == "edge-outward"``, what ``hil.acquire``'s default outward
approach produces).** Each gimbal reading is then off by ``sᵢ·δ_g + eᵢ``: sᵢ = ±1 the side the
count was entered from (:meth:`EncoderModel.rest_signs`, +1 for a count ≥ 0), δ_g the rest offset
of gimbal g (unknown, the same for every sample; ``identify`` estimates it with the axes, prior
coast ``EncoderModel.coast_prior_counts`` ± ``coast_prior_sd_counts``) and eᵢ the spread around it,
σ = ``edge_coast_sd_counts``·step (⊕ noise ⊕ play); the platform keeps step/√12. The two δ_g are
shared nuisance unknowns, so the per-sample blocks are taken over (axes, δ_ψ, δ_θ) (6×6, αᵢ, βᵢ
eliminated as above), summed, the δ prior added once, and δ eliminated by a second Schur
complement at the end (:func:`joint_information`, :func:`rest_prior_information`,
:func:`marginal_information`)::

    G = P_δ + Σᵢ Gᵢ,   Gᵢ = Schur_q([Aᵢ Dᵢ], Bᵢ),   Dᵢ = −∂rᵢ/∂(ψ,θ)·diag(sᵢ)   (3×2)
    F = G_aa − G_aδ G_δδ⁻¹ G_δa

Without that last step (δ taken as known) the bound would be optimistic. The sequential design
carries the 6×6 G between the stages, because the first and second sessions share δ.

The prior population of axes (:class:`AxisPrior`) is the anatomical spread reported by
Isman & Inman (1969) for the subtalar axis and Inman (1976) for the talocrural axis; the expected
bound is taken over a small deterministic cubature set of it (:meth:`AxisPrior.points`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp.anatomy import AXIS_PRIOR_MEAN_DEG, AXIS_PRIOR_SD_DEG
from ankle_ocp import kinematics as kin
from ankle_ocp.chain import ChainError, ChainModel, solve_path
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.errors import SolverFailure
from identification.residuals import rotation_residual


# --- symbolic per-sample information ------------------------------------------------------------

def _schur_q(A, B):
    """``AᵀA − AᵀB(BᵀB)⁻¹BᵀA`` (SX): the information about the shared unknowns (A's columns)
    that survives not knowing one sample's α, β (B's two columns)."""
    BtB = ca.mtimes(B.T, B)
    BtA = ca.mtimes(B.T, A)
    det = BtB[0, 0] * BtB[1, 1] - BtB[0, 1] * BtB[1, 0]
    inv = ca.vertcat(ca.horzcat(BtB[1, 1], -BtB[0, 1]), ca.horzcat(-BtB[1, 0], BtB[0, 0])) / det
    F = ca.mtimes(A.T, A) - ca.mtimes(BtA.T, ca.mtimes(inv, BtA))
    return 0.5 * (F + F.T)


@lru_cache(maxsize=None)
def sample_information() -> ca.Function:
    """``F(axes[4], q[2], meas[3], sigma[3]) → 4×4`` marginal Fisher information of one sample.

    Evaluated at a consistent point (the measured orientation equals the model's), which is where
    the Cramér-Rao bound is defined; ``meas`` and ``sigma`` in radians.
    """
    ax = ca.SX.sym("axes", 4)
    q = ca.SX.sym("q", 2)
    meas = ca.SX.sym("meas", 3)
    sig = ca.SX.sym("sigma", 3)
    r = rotation_residual("ml")(ax, q, meas, sig)
    F = _schur_q(ca.jacobian(r, ax), ca.jacobian(r, q))
    return ca.Function("sample_information", [ax, q, meas, sig], [F], ["axes", "q", "meas", "sigma"], ["F"])


@lru_cache(maxsize=None)
def sample_information_rest() -> ca.Function:
    """``G(axes[4], q[2], meas[3], sigma[3], signs[2]) → 6×6``: one sample's information about
    (θz, θy, φz, φy, δ_ψ, δ_θ) with its α, β eliminated, for readings off by ``signs·δ`` on the
    gimbals (edge-outward servo rest; the corrected reading is reading − s·δ, as in ``identify``)."""
    ax = ca.SX.sym("axes", 4)
    q = ca.SX.sym("q", 2)
    meas = ca.SX.sym("meas", 3)
    sig = ca.SX.sym("sigma", 3)
    sgn = ca.SX.sym("signs", 2)
    r = rotation_residual("ml")(ax, q, meas, sig)
    Jm = ca.jacobian(r, meas)
    D = -ca.horzcat(Jm[:, 0] * sgn[0], Jm[:, 1] * sgn[1])
    G = _schur_q(ca.horzcat(ca.jacobian(r, ax), D), ca.jacobian(r, q))
    return ca.Function("sample_information_rest", [ax, q, meas, sig, sgn], [G],
                       ["axes", "q", "meas", "sigma", "signs"], ["G"])


def axis_variances(cov4, axes):
    """(sd_T², sd_S²) in rad² from the 4×4 covariance of (θz, θy, φz, φy); numpy or CasADi."""
    m = kin.ops(cov4, axes)
    return (cov4[0, 0] + m.cos(axes[0]) ** 2 * cov4[1, 1],
            cov4[2, 2] + m.cos(axes[2]) ** 2 * cov4[3, 3])


# --- prior population of axes ---------------------------------------------------------------------

@dataclass(frozen=True)
class AxisPrior:
    """Independent Gaussian prior of (θz, θy, φz, φy), degrees, right-foot frame.

    Defaults:

    * STJ: Isman R.E., Inman V.T., "Anthropometric studies of the human foot and ankle",
      Bull. Prosthet. Res. 10-11:97-129, 1969 — subtalar axis inclined 42° ± 9° to the horizontal
      (→ φz) and deviated 23° ± 11° medially from the long axis of the foot (→ φy).
    * TTJ: Inman V.T., "The Joints of the Ankle", Williams & Wilkins, 1976 — talocrural axis
      82.7° ± 3.7° from the vertical (→ θz = 90° − 82.7° = 7.3° ± 3.7°). Its direction in the
      transverse plane (θy) is taken as the project's nominal 80° with an assumed ± 6° spread
      (the reported external rotation of the ankle axis varies by about that much).
    """

    mean_deg: tuple[float, float, float, float] = AXIS_PRIOR_MEAN_DEG
    sd_deg: tuple[float, float, float, float] = AXIS_PRIOR_SD_DEG

    def points(self, kind: str = "cubature") -> tuple[np.ndarray, np.ndarray]:
        """Deterministic sample set of the prior: (k, 4) axis angles in degrees and weights (sum 1).

        ``cubature``: the third-degree spherical-radial cubature rule (Arasaratnam & Haykin 2009):
        2d = 8 points at mean ± √d·σ along each prior axis (d = 4: ±2σ), equal weights; exact for
        polynomials of degree 3. ``cubature+mean`` adds the mean (weight ⅕, the rest ⅒ each,
        which keeps the nominal patient in the objective). ``mean``: the mean only.
        """
        mu, sd = np.asarray(self.mean_deg, float), np.asarray(self.sd_deg, float)
        if kind == "mean":
            return mu[None, :], np.ones(1)
        d = len(mu)
        pts = []
        for j in range(d):
            for s in (1.0, -1.0):
                p = mu.copy()
                p[j] += s * math.sqrt(d) * sd[j]
                pts.append(p)
        pts = np.array(pts)
        if kind == "cubature":
            return pts, np.full(len(pts), 1.0 / len(pts))
        if kind == "cubature+mean":
            return np.vstack([mu, pts]), np.concatenate([[0.2], np.full(len(pts), 0.1)])
        raise ValueError(kind)


DEFAULT_PRIOR = AxisPrior()


# --- numeric bound ------------------------------------------------------------------------------

def chain_states(axes_deg, pattern_deg: np.ndarray) -> np.ndarray:
    """(n, 3) true (α, β, φ) in radians at each gimbal pose, by continuation along the pattern."""
    poses = solve_path(ChainModel.from_angles(np.radians(axes_deg)), pattern_deg[:, 0], pattern_deg[:, 1])
    return np.radians([[p.alpha_deg, p.beta_deg, p.phi_deg] for p in poses])


def uses_rest_offsets(encoders: EncoderModel) -> bool:
    """True if the readings carry the per-gimbal rest offsets δ (edge-outward servo rest)."""
    return encoders.rest == "edge-outward" and bool(encoders.gimbal_counts_per_rev)


def shared_size(encoders: EncoderModel) -> int:
    """Size of the shared unknowns the information is about: 4 axis angles (+ δ_ψ, δ_θ if any)."""
    return 6 if uses_rest_offsets(encoders) else 4


def pose_signs(encoders: EncoderModel, poses_deg: np.ndarray) -> np.ndarray:
    """(n, 2) side s = ±1 each gimbal enters the count of each pose from (zeros for ``uniform``)."""
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    return encoders.rest_signs(np.column_stack([P, np.zeros(len(P))]))


def joint_information(axes_deg, pattern_deg: np.ndarray, encoders: EncoderModel | None = None,
                      states: np.ndarray | None = None) -> np.ndarray:
    """Data information (rad⁻²) about the shared unknowns (:func:`shared_size`: the axis angles,
    then δ_ψ, δ_θ for an edge-outward rest model), the α_i, β_i eliminated, no prior on δ.

    Edge-outward (a rig): a pose visited again is counted once. The servo comes back to rest where
    it rested before and the platform to the same yaw, so the revisit re-reads the same errors;
    counting it as an independent sample would make the bound too small. Uniform quantisation (a fresh rest each visit) keeps every sample."""
    enc = encoders or EncoderModel.paper()
    pattern_deg = np.asarray(pattern_deg, float).reshape(-1, 2)
    st = chain_states(axes_deg, pattern_deg) if states is None else np.asarray(states, float)
    if uses_rest_offsets(enc):
        keep = np.sort(np.unique(np.round(pattern_deg, 6), axis=0, return_index=True)[1])
        pattern_deg, st = pattern_deg[keep], st[keep]
    n = len(pattern_deg)
    ax = np.radians(axes_deg)
    meas = np.column_stack([np.radians(pattern_deg), st[:, 2]])
    sig = np.radians(enc.sigma_deg())
    if not uses_rest_offsets(enc):
        return _sum_blocks(np.asarray(sample_information().map(n)(ax, st[:, :2].T, meas.T, sig)), n, 4)
    sg = pose_signs(enc, pattern_deg)
    return _sum_blocks(np.asarray(sample_information_rest().map(n)(ax, st[:, :2].T, meas.T, sig, sg.T)), n, 6)


def rest_prior_information(encoders: EncoderModel, sd_counts: float | str | None = "encoders") -> np.ndarray:
    """Prior information (rad⁻²) on the shared unknowns: 1/sd² on each δ_g, zero elsewhere.

    ``sd_counts="encoders"``: ``identify``'s prior, the one the encoder model carries
    (``EncoderModel.coast_prior_sd_counts``: by default the coast uniform over the half count past the
    entry edge); a number: that sd for both gimbals; ``None``: no prior
    (δ a pure nuisance). All zeros (4×4) without rest offsets."""
    p = shared_size(encoders)
    P = np.zeros((p, p))
    if p == 6 and sd_counts is not None:
        sd = encoders.coast_prior_sd_counts if isinstance(sd_counts, str) else (sd_counts, sd_counts)
        P[4:, 4:] = np.diag(1.0 / np.radians(np.asarray(sd, float) * encoders.gimbal_step_deg) ** 2)
    return P


def marginal_information(G: np.ndarray) -> np.ndarray:
    """4×4 information about the axis angles from the information G about (axes[, δ]): the Schur
    complement ``G_aa − G_aδ G_δδ⁻¹ G_δa`` (δ unknown, eliminated exactly)."""
    G = np.asarray(G, float)
    if G.shape[0] == 4:
        return G
    F = G[:4, :4] - G[:4, 4:] @ np.linalg.solve(G[4:, 4:], G[4:, :4])
    return 0.5 * (F + F.T)


#: ``rest_prior_sd_counts`` default: identify's prior on the rest offset, as the encoder model carries it
REST_PRIOR = "encoders"


def information(axes_deg, pattern_deg: np.ndarray, encoders: EncoderModel | None = None,
                states: np.ndarray | None = None, rest_prior_sd_counts: float | str | None = REST_PRIOR) -> np.ndarray:
    """4×4 Fisher information (rad⁻²) of the axis angles for the poses ``pattern_deg`` (n, 2).

    ``states`` (n, 3): true (α, β, φ) in radians if already known, else solved on the closed chain.
    With an edge-outward rest model the per-gimbal rest offsets δ are marginalised (prior sd
    ``rest_prior_sd_counts`` counts as in ``identify``; ``None``: no prior; ``0``: δ known).
    """
    enc = encoders or EncoderModel.paper()
    G = joint_information(axes_deg, pattern_deg, enc, states)
    if G.shape[0] == 4 or rest_prior_sd_counts == 0:
        return G[:4, :4]
    return marginal_information(G + rest_prior_information(enc, rest_prior_sd_counts))


def _sum_blocks(Fm: np.ndarray, n: int, p: int = 4) -> np.ndarray:
    return Fm.reshape(p, n, p).sum(axis=1)


@dataclass
class Bound:
    """Cramér-Rao bound of one pattern for one patient (degrees)."""

    ttj_sd_deg: float
    stj_sd_deg: float
    cov_rad2: np.ndarray  # 4×4 inverse Fisher information
    n: int


@casadi_serial
def crb(axes_deg, pattern_deg: np.ndarray, encoders: EncoderModel | None = None,
        rest_prior_sd_counts: float | str | None = REST_PRIOR) -> Bound:
    """Cramér-Rao bound of the TTJ and STJ directions (RMS angle, degrees) for ``pattern_deg``.

    Reproduces reference-values.md: paper pattern at (10, 79, 42, 22) → 1.18°, 0.74° (uniform
    quantisation). With an edge-outward rest model the rest offsets δ are marginalised (see
    :func:`information` for ``rest_prior_sd_counts``).
    """
    enc = encoders or EncoderModel.paper()
    pattern_deg = np.asarray(pattern_deg, float)
    n = len(pattern_deg)
    try:
        st = chain_states(axes_deg, pattern_deg)
    except ChainError as exc:
        raise SolverFailure(f"the pattern is not reachable for axes {tuple(axes_deg)}: {exc}") from None
    ax = np.radians(axes_deg)
    F = information(axes_deg, pattern_deg, enc, st, rest_prior_sd_counts)
    w, V = np.linalg.eigh(F)
    if w[0] <= w[-1] * 1e-14:
        return Bound(math.inf, math.inf, np.full((4, 4), np.inf), n)
    C = (V / w) @ V.T
    vt, vs = axis_variances(C, ax)
    return Bound(math.degrees(math.sqrt(vt)), math.degrees(math.sqrt(vs)), C, n)
