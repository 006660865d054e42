"""The identification NLP's named variables (identification.nlp) and the numeric layout they share."""
from __future__ import annotations

import numpy as np

from identification.nlp import NlpLayout, decision_struct, pack_parameters, parameter_size, parameter_struct, sample_data


def test_named_decision_variables_are_the_numeric_layout():
    for positions in (False, True):
        n = 5
        X, lay = decision_struct(n, positions), NlpLayout(n, positions)
        assert X.size == lay.n_x
        assert X.f["axes"] == list(range(lay.n_x))[lay.axes()]
        assert X.f["q"] == list(range(lay.n_x))[lay.joint()]
        assert np.array_equal(np.asarray(X.i["q"]), np.arange(4, 4 + 2 * n).reshape(n, 2).T)  # column i = (α_i, β_i)
        if positions:
            assert X.f["lengths"] == list(range(lay.n_x))[lay.lengths()]
            assert X.f["aux"] == list(range(lay.n_x))[lay.aux()]


def test_named_parameters_are_the_packed_vector():
    rng = np.random.default_rng(2)
    n = 4
    meas, heel = rng.uniform(-0.3, 0.3, (n, 3)), rng.uniform(-50, 50, (n, 3))
    sigma = np.array([0.003, 0.004, 0.001])
    p = pack_parameters(meas, sigma, heel, 0.05, 75.0, "ml")
    P = parameter_struct(n)
    assert P.size == parameter_size(n) == len(p)
    for name, value in (("meas", meas.T), ("sigma", sigma), ("heel", heel.T), ("sigma_p", 0.05), ("d", 75.0)):
        np.testing.assert_array_equal(p[P.f[name]], np.ravel(value, order="F"))
    np.testing.assert_array_equal(sample_data(p, n), p[P.f["data"]].reshape(21, n, order="F"))
