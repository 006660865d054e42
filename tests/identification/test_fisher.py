"""Fisher information / Cramér-Rao bound reproduces reference-values.md; prior set."""
import numpy as np
import pytest

from ankle_ocp.encoders import EncoderModel
from ankle_ocp.formats.pattern import parse_pattern
from identification.fisher import DEFAULT_PRIOR, crb

AXES = (10.0, 79.0, 42.0, 22.0)


@pytest.mark.parametrize("spec,ttj,stj", [("paper", 1.18, 0.74), ("grid:20:7", 0.19, 0.12), ("grid:20:10", 0.14, 0.09)])
def test_crb_reproduces_reference_values(spec, ttj, stj):
    b = crb(AXES, parse_pattern(spec), EncoderModel.paper())
    assert round(b.ttj_sd_deg, 2) == ttj and round(b.stj_sd_deg, 2) == stj, (b.ttj_sd_deg, b.stj_sd_deg)


def test_bound_scales_with_encoders_and_samples():
    pat = parse_pattern("paper")
    b1 = crb(AXES, pat)
    b2 = crb(AXES, np.vstack([pat, pat]))
    assert b2.ttj_sd_deg == pytest.approx(b1.ttj_sd_deg / np.sqrt(2), rel=1e-9)
    noisy = crb(AXES, pat, EncoderModel.paper(noise_deg=0.2, backlash_deg=0.5))
    assert noisy.ttj_sd_deg > 1.5 * b1.ttj_sd_deg


def test_prior_points():
    pts, w = DEFAULT_PRIOR.points("cubature")
    assert pts.shape == (8, 4) and np.isclose(w.sum(), 1.0)
    assert np.allclose(pts.mean(axis=0), DEFAULT_PRIOR.mean_deg)
    # the cubature set reproduces the prior's variances
    assert np.allclose(((pts - DEFAULT_PRIOR.mean_deg) ** 2 * w[:, None]).sum(axis=0), np.square(DEFAULT_PRIOR.sd_deg))


# --- edge-outward rest model: per-gimbal rest offsets δ marginalised ------------------------------

from ankle_ocp import kinematics as kin  # noqa: E402
from ankle_ocp.encoders import EDGE_COAST_PRIOR_SD_COUNTS, EDGE_SPREAD_START_COUNTS  # noqa: E402
from identification.fisher import chain_states, information, pose_signs  # noqa: E402


def _edge(spread=0.04):
    return EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=spread)


@pytest.mark.parametrize("spec", ["paper", "grid:15:5", "grid:20:7"])
@pytest.mark.parametrize("spread", [0.04, EDGE_SPREAD_START_COUNTS])
def test_edge_bound_lies_between_delta_known_and_uniform(spec, spread):
    pat = parse_pattern(spec)
    enc = _edge(spread)
    known = crb(AXES, pat, enc, rest_prior_sd_counts=0)
    marg = crb(AXES, pat, enc)                                   # δ marginalised, identify's prior
    free = crb(AXES, pat, enc, rest_prior_sd_counts=None)        # δ marginalised, no prior
    uni = crb(AXES, pat, EncoderModel.paper())
    for axis in ("ttj_sd_deg", "stj_sd_deg"):
        k, m, f, u = (getattr(b, axis) for b in (known, marg, free, uni))
        assert k <= m * (1 + 1e-9) and m <= f * (1 + 1e-9), (axis, k, m, f)
        assert m < u, (axis, m, u)
    # marginalising δ costs something: the bound with δ known would be optimistic
    assert marg.ttj_sd_deg > known.ttj_sd_deg * (1 + 1e-4)


def test_edge_bound_matches_finite_difference_fisher_information():
    """Independent of the residual formulation: readings y(θ) = zxy(R(T,α_i)R(S,β_i)) + (s_i·δ, 0)
    as an explicit function of all unknowns (axes, δ, every α_i, β_i), its Jacobian by central
    differences, F = JᵀΣ⁻¹J + prior on δ; the axes' block of F⁻¹ is the bound's covariance."""
    pat = parse_pattern("grid:15:4")
    enc = _edge(0.05)
    n = len(pat)
    st = chain_states(AXES, pat)
    sg = pose_signs(enc, pat)
    sig = np.radians(enc.sigma_deg())

    def readings(x):
        ax, d, q = x[:4], x[4:6], x[6:].reshape(n, 2)
        T, S = kin.axis_from_angles(ax[0], ax[1]), kin.axis_from_angles(ax[2], ax[3])
        y = np.array([kin.zxy_angles(kin.foot_rotation(T, S, a, b)) for a, b in q])
        y[:, :2] += sg * d
        return (y / sig).ravel()

    x0 = np.concatenate([np.radians(AXES), np.zeros(2), st[:, :2].ravel()])
    assert np.allclose(readings(x0).reshape(n, 3) * sig, np.column_stack([np.radians(pat), st[:, 2]]), atol=1e-9)
    h = 1e-6
    J = np.column_stack([(readings(x0 + h * e) - readings(x0 - h * e)) / (2 * h) for e in np.eye(len(x0))])
    F = J.T @ J
    F[4:6, 4:6] += np.eye(2) / np.radians(EDGE_COAST_PRIOR_SD_COUNTS * enc.gimbal_step_deg) ** 2
    C = np.linalg.inv(F)[:4, :4]
    ref = np.linalg.inv(C)
    got = information(AXES, pat, enc)
    assert np.allclose(got, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max()), (got, ref)
    b = crb(AXES, pat, enc)
    assert np.allclose(b.cov_rad2, C, rtol=1e-5)


def test_uniform_model_is_unchanged_by_the_rest_code():
    pat = parse_pattern("paper")
    F = information(AXES, pat, EncoderModel.paper())
    assert F.shape == (4, 4)
    b = crb(AXES, pat)
    assert round(b.ttj_sd_deg, 2) == 1.18 and round(b.stj_sd_deg, 2) == 0.74


def test_a_per_gimbal_rest_prior_reaches_the_bound_and_identify():
    """The coast prior is part of the encoder model (per gimbal): the bound's prior information and
    identify's recorded prior follow it, and a tighter prior lands between the wide prior and δ known."""
    import math as _math
    from dataclasses import replace as _replace

    from ankle_ocp.formats.pattern import parse_pattern
    from identification.fisher import crb, rest_prior_information

    enc = EncoderModel.paper(rest="edge-outward")
    tight = _replace(enc, coast_prior_counts=(0.35, 0.37), coast_prior_sd_counts=(0.03, 0.02))
    step = _math.radians(enc.gimbal_step_deg)
    P0, P1 = rest_prior_information(enc), rest_prior_information(tight)
    assert P0[4, 4] == pytest.approx(1 / (EDGE_COAST_PRIOR_SD_COUNTS * step) ** 2)
    assert P1[4, 4] == pytest.approx(1 / (0.03 * step) ** 2) and P1[5, 5] == pytest.approx(1 / (0.02 * step) ** 2)
    pattern = parse_pattern("paper")
    b0, b1, known = crb(AXES, pattern, enc), crb(AXES, pattern, tight), crb(AXES, pattern, enc, 0)
    for a in ("ttj_sd_deg", "stj_sd_deg"):
        assert getattr(known, a) < getattr(b1, a) < getattr(b0, a)
