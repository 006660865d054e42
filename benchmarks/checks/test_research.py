"""Checks of the research-only analysis in :mod:`benchmarks.research` (``make benchmarks-check``):
the linearised ML maps and the bounds the design benchmark compares against, against actual fits."""
import math
from dataclasses import replace

import numpy as np
import pytest

from ankle_ocp.encoders import EDGE_SPREAD_FLOOR_COUNTS, EncoderModel
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.model import PatientModel
from ankle_ocp.simulate import simulate_session
from benchmarks.research import (axis_errors_deg, crb_at_rest_offsets, crb_sessions, expected_crb, paper_estimator_sd,
                                 reading_influence, rest_prior_pull)
from identification.fisher import axis_variances, crb, pose_signs
from identification.fit import identify

AXES = (10.0, 79.0, 42.0, 22.0)


def test_paper_estimator_is_not_better_than_the_bound():
    pat = parse_pattern("paper")
    t, s = paper_estimator_sd(AXES, pat)
    b = crb(AXES, pat)
    assert t >= b.ttj_sd_deg * (1 - 1e-9) and s >= b.stj_sd_deg * (1 - 1e-9)


def test_expected_bound_over_the_prior():
    e = expected_crb(parse_pattern("paper"))
    assert 0.8 < e["ttj_rms_deg"] < 1.6 and e["unreachable"] == 0


def test_reading_influence_predicts_what_a_fixed_reading_error_does_to_the_estimate():
    """The linearised map from a fixed error of the readings to the ML axes (used to tell a rig's
    repeatable errors, a bias, from the random errors the bound is about) against an actual fit."""
    axes = (10.0, 79.0, 42.0, 22.0)
    P = parse_pattern("grid:18:4")
    enc = EncoderModel.paper()
    exact, _ = simulate_session(PatientModel(*axes), P, EncoderModel.exact(), seed=0)
    e = np.random.default_rng(5).normal(0.0, 0.03, (len(P), 3))            # a fixed error, degrees
    s = replace(exact, psi_deg=exact.psi_deg + e[:, 0], theta_deg=exact.theta_deg + e[:, 1],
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
    axes = (10.0, 79.0, 42.0, 22.0)
    P = parse_pattern("paper")
    exact, _ = simulate_session(PatientModel(*axes), P, EncoderModel.exact(), seed=0)
    # identify's spread estimate hits its floor on exact readings: linearise with the same weights
    enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=EDGE_SPREAD_FLOOR_COUNTS)
    s = replace(exact, comments=["servo_rest: edge-outward"])       # readings exact: the true offset is 0
    fits = {}
    for coast in (0.45, 0.35):                                      # prior offset 0.05 and 0.15 count
        m = identify(s, replace(enc, coast_prior_counts=(coast, coast))).model
        fits[coast] = np.radians([m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg])
    K = rest_prior_pull(axes, P, enc)
    pred = K @ np.radians(np.array([0.10, 0.10]) * enc.gimbal_step_deg)   # (prior 0.15) - (prior 0.05)
    got = fits[0.35] - fits[0.45]
    assert np.degrees(np.abs(pred)).max() > 0.01                     # a bias worth predicting
    assert np.allclose(got, pred, atol=0.03 * np.abs(pred).max()), (np.degrees(got), np.degrees(pred))


def test_bound_at_fixed_rest_offsets_is_the_linearised_estimator_and_sits_between_known_and_bayesian():
    """The bound for one rig (δ fixed, identify's prior pulling it towards the prior mean): built from
    the Schur-eliminated information, it must equal the linearised estimator of the full problem
    (random part L Σ Lᵀ from :func:`reading_influence`, bias from :func:`rest_prior_pull`), and with
    δ at the prior mean it lies between δ known and the Bayesian (prior-marginalised) bound."""
    P = parse_pattern("paper")
    enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=0.02)
    step = math.radians(enc.gimbal_step_deg)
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
    assert two.ttj_sd_deg < crb_sessions(AXES, [P[:8], P[8:]], enc).ttj_sd_deg


def test_two_session_influence_is_the_bound_for_one_rig_with_a_rest_offset_pair_each():
    """Several sessions identified together (the sequential design) carry a δ pair each: the reading
    influence with ``sessions`` must reproduce the bound for this rig of the two patterns (random part
    L Σ Lᵀ plus the bias of each session's prior pull, written as the reading error s·(δ − μ) it stands
    for), and differ from the one-session map that shares δ (benchmarks/design.py's control variate
    relies on both)."""
    P = parse_pattern("paper")
    enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=0.03)
    step = math.radians(enc.gimbal_step_deg)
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
