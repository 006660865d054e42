"""Fisher information / Cramér-Rao bound reproduces reference-values.md; prior set; paper estimator."""
import numpy as np
import pytest

from ankle_ocp.encoders import EncoderModel
from ankle_ocp.formats.pattern import parse_pattern
from identification.fisher import DEFAULT_PRIOR, crb, expected_crb, paper_estimator_sd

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


def test_paper_estimator_is_not_better_than_the_bound():
    pat = parse_pattern("paper")
    t, s = paper_estimator_sd(AXES, pat)
    b = crb(AXES, pat)
    assert t >= b.ttj_sd_deg * (1 - 1e-9) and s >= b.stj_sd_deg * (1 - 1e-9)


def test_prior_points_and_expected_bound():
    pts, w = DEFAULT_PRIOR.points("cubature")
    assert pts.shape == (8, 4) and np.isclose(w.sum(), 1.0)
    assert np.allclose(pts.mean(axis=0), DEFAULT_PRIOR.mean_deg)
    # the cubature set reproduces the prior's variances
    assert np.allclose(((pts - DEFAULT_PRIOR.mean_deg) ** 2 * w[:, None]).sum(axis=0), np.square(DEFAULT_PRIOR.sd_deg))
    e = expected_crb(parse_pattern("paper"))
    assert 0.8 < e["ttj_rms_deg"] < 1.6 and e["unreachable"] == 0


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


def test_reading_influence_predicts_what_a_fixed_reading_error_does_to_the_estimate():
    """The linearised map from a fixed error of the readings to the ML axes (used to tell a rig's
    repeatable errors, a bias, from the random errors the bound is about) against an actual fit."""
    from dataclasses import replace as _replace

    from ankle_ocp.model import PatientModel
    from ankle_ocp.formats.pattern import parse_pattern
    from ankle_ocp.simulate import simulate_session
    from identification.fisher import axis_errors_deg, reading_influence
    from identification.fit import identify

    axes = (10.0, 79.0, 42.0, 22.0)
    P = parse_pattern("grid:18:4")
    enc = EncoderModel.paper()
    exact, _ = simulate_session(PatientModel(*axes), P, EncoderModel.exact(), seed=0)
    e = np.random.default_rng(5).normal(0.0, 0.03, (len(P), 3))            # a fixed error, degrees
    s = _replace(exact, psi_deg=exact.psi_deg + e[:, 0], theta_deg=exact.theta_deg + e[:, 1],
                 phi_deg=exact.phi_deg + e[:, 2])
    L = reading_influence(axes, P, enc)
    pred = L.reshape(4, -1) @ np.radians(e).ravel()
    m = identify(s, enc).model
    got = np.radians([m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg]) - np.radians(axes)
    assert np.allclose(got, pred, atol=0.03 * np.abs(pred).max() + 1e-6), (np.degrees(got), np.degrees(pred))
    t, st = axis_errors_deg(pred, axes)
    assert 0.005 < t < 0.3 and 0.005 < st < 0.3


def test_rest_prior_pull_predicts_what_a_shifted_prior_mean_does_to_the_estimate():
    """A rest-offset prior centred off the rig's real coast biases the axes the same way in every
    session; :func:`rest_prior_pull` is that bias to first order, checked against identify run with
    two prior means on the same (noise-free, edge-outward) readings."""
    from dataclasses import replace as _replace

    from ankle_ocp.model import PatientModel
    from ankle_ocp.formats.pattern import parse_pattern
    from ankle_ocp.simulate import simulate_session
    from ankle_ocp.encoders import EDGE_SPREAD_FLOOR_COUNTS
    from identification.fisher import rest_prior_pull
    from identification.fit import identify

    axes = (10.0, 79.0, 42.0, 22.0)
    P = parse_pattern("paper")
    exact, _ = simulate_session(PatientModel(*axes), P, EncoderModel.exact(), seed=0)
    # identify's spread estimate hits its floor on exact readings: linearise with the same weights
    enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=EDGE_SPREAD_FLOOR_COUNTS)
    s = _replace(exact, comments=["servo_rest: edge-outward"])       # readings exact: the true offset is 0
    fits = {}
    for coast in (0.45, 0.35):                                      # prior offset 0.05 and 0.15 count
        m = identify(s, _replace(enc, coast_prior_counts=(coast, coast))).model
        fits[coast] = np.radians([m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg])
    K = rest_prior_pull(axes, P, enc)
    pred = K @ np.radians(np.array([0.10, 0.10]) * enc.gimbal_step_deg)   # (prior 0.15) - (prior 0.05)
    got = fits[0.35] - fits[0.45]
    assert np.degrees(np.abs(pred)).max() > 0.01                     # a bias worth predicting
    assert np.allclose(got, pred, atol=0.03 * np.abs(pred).max()), (np.degrees(got), np.degrees(pred))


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


def test_bound_at_fixed_rest_offsets_is_the_linearised_estimator_and_sits_between_known_and_bayesian():
    """The bound for one rig (δ fixed, identify's prior pulling it towards the prior mean): built from
    the Schur-eliminated information, it must equal the linearised estimator of the full problem
    (random part L Σ Lᵀ from :func:`reading_influence`, bias from :func:`rest_prior_pull`), and with
    δ at the prior mean it lies between δ known and the Bayesian (prior-marginalised) bound."""
    import math as _math

    from identification.fisher import axis_variances, crb_at_rest_offsets, reading_influence, rest_prior_pull

    P = parse_pattern("paper")
    enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=0.02)
    step = _math.radians(enc.gimbal_step_deg)
    true = np.array([0.5 - 0.37, 0.5 - 0.30])                        # a rig coasting 0.37 / 0.30 count
    b = crb_at_rest_offsets(AXES, P, enc, true)
    L = reading_influence(AXES, P, enc).reshape(4, -1)
    Sigma = np.diag(np.tile(np.radians(enc.sigma_deg()) ** 2, len(P)))
    bias = rest_prior_pull(AXES, P, enc) @ ((0.5 - np.array(enc.coast_prior_counts) - true) * step)
    C = L @ Sigma @ L.T + np.outer(bias, bias)
    assert np.allclose(b.cov_rad2, C, rtol=1e-6, atol=1e-6 * np.abs(C).max())
    vt, vs = axis_variances(C, np.radians(AXES))
    assert b.ttj_sd_deg == pytest.approx(np.degrees(np.sqrt(vt)), rel=1e-6)
    at_mean = crb_at_rest_offsets(AXES, P, enc, 0.5 - np.array(enc.coast_prior_counts))
    known, bayes = crb(AXES, P, enc, 0), crb(AXES, P, enc)
    for a in ("ttj_sd_deg", "stj_sd_deg"):
        assert getattr(known, a) <= getattr(at_mean, a) * (1 + 1e-9) and getattr(at_mean, a) < getattr(bayes, a)
    assert b.ttj_sd_deg > at_mean.ttj_sd_deg                         # the prior's pull costs accuracy
    # two sessions, a δ pair each: with both at the prior mean, between δ known and crb_sessions
    two = crb_at_rest_offsets(AXES, [P[:8], P[8:]], enc, 0.5 - np.array(enc.coast_prior_counts))
    from identification.fisher import crb_sessions
    assert two.ttj_sd_deg < crb_sessions(AXES, [P[:8], P[8:]], enc).ttj_sd_deg


def test_two_session_influence_is_the_bound_for_one_rig_with_a_rest_offset_pair_each():
    """Several sessions identified together (the sequential design) carry a δ pair each: the reading
    influence with ``sessions`` must reproduce the bound for this rig of the two patterns (random part
    L Σ Lᵀ plus the bias of each session's prior pull, written as the reading error s·(δ − μ) it stands
    for), and differ from the one-session map that shares δ (benchmarks/design.py's control variate
    relies on both)."""
    import math as _math

    from identification.fisher import axis_variances, crb_at_rest_offsets, pose_signs, reading_influence

    P = parse_pattern("paper")
    enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=0.03)
    step = _math.radians(enc.gimbal_step_deg)
    mu = 0.5 - np.array(enc.coast_prior_counts)
    true = np.array([[0.5 - 0.37, 0.5 - 0.30], [0.5 - 0.20, 0.5 - 0.33]])   # each session's own coast
    ses = np.r_[np.zeros(8, int), np.ones(len(P) - 8, int)]
    L = reading_influence(AXES, P, enc, sessions=ses)
    sg = np.vstack([pose_signs(enc, P[:8]), pose_signs(enc, P[8:])])
    err = sg * (true[ses] - mu) * step                                 # the gimbals' reading error per sample
    bias = np.einsum("anc,nc->a", L[:, :, :2], err)
    Lf = L.reshape(4, -1)
    C = Lf @ np.diag(np.tile(np.radians(enc.sigma_deg()) ** 2, len(P))) @ Lf.T + np.outer(bias, bias)
    b = crb_at_rest_offsets(AXES, [P[:8], P[8:]], enc, true)
    assert np.allclose(b.cov_rad2, C, rtol=1e-6, atol=1e-6 * np.abs(C).max())
    vt, vs = axis_variances(C, np.radians(AXES))
    assert b.stj_sd_deg == pytest.approx(np.degrees(np.sqrt(vs)), rel=1e-6)
    one = reading_influence(AXES, P, enc)
    assert not np.allclose(one, L, rtol=1e-3)
