"""Fisher information / Cramér-Rao bound reproduces reference-values.md; prior set; paper estimator."""
import numpy as np
import pytest

from hil.encoders import EncoderModel
from hil.patterns import parse_pattern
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
