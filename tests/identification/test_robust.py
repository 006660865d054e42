"""Robust loss against a gross outlier; backlash offsets; estimator recorded in the model."""
import numpy as np
import pytest

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.simulate import simulate_session
from identification.robust import approach_directions, identify_robust
from ankle_ocp.formats.session import Session

TRUTH = PatientModel(10.0, 79.0, 42.0, 22.0)


def _err(res):
    m = res.model
    return axis_angle_between_deg(m.ttj_axis(), TRUTH.ttj_axis()), axis_angle_between_deg(m.stj_axis(), TRUTH.stj_axis())


@pytest.fixture(scope="module")
def outlier_session():
    s, _ = simulate_session(TRUTH, parse_pattern("grid:15:6"), EncoderModel.paper(), seed=1)
    phi = s.phi_deg.copy()
    phi[7] += 8.0  # a gross outlier: a skipped platform-encoder burst
    return Session(s.psi_deg, s.theta_deg, phi, None, source="outlier")


def test_gross_outlier_ruins_least_squares(outlier_session):
    res = identify_robust(outlier_session, loss="l2")
    assert max(_err(res)) > 2.0


@pytest.mark.parametrize("loss,tol", [("cauchy", 0.3), ("huber", 0.6)])
def test_robust_loss_resists_gross_outlier(outlier_session, loss, tol):
    res = identify_robust(outlier_session, loss=loss)
    e = _err(res)
    assert max(e) < tol, e
    fit = res.model.to_dict()["fit"]
    assert fit["estimator"] == "ml" and fit["loss"] == loss and fit["outliers"] == [7]
    assert res.sd_deg["ttj"] < 0.6  # the outlier is down-weighted in the reported uncertainty too


def test_paper_objective_still_available(outlier_session):
    res = identify_robust(outlier_session, loss="cauchy", estimator="paper")
    assert max(_err(res)) < 0.5 and res.model.to_dict()["fit"]["estimator"] == "paper"


def test_backlash_offsets_reduce_error():
    enc = EncoderModel.paper(backlash_deg=1.0)
    s, _ = simulate_session(TRUTH, parse_pattern("grid:15:6"), enc, seed=1)
    plain = identify_robust(s, enc, loss="l2")
    play = identify_robust(s, enc, loss="l2", play=True)
    assert max(_err(play)) < 0.6 * max(_err(plain))
    b = play.model.to_dict()["fit"]["play_deg"]
    assert all(0.2 < x < 1.0 for x in b), b  # true half-play 0.5 deg


def test_approach_directions():
    s = Session(np.array([0, 5, 5, 2, 2.0]), np.array([1, 1, 4, 4, 0.0]), np.zeros(5), None)
    d = approach_directions(s)
    assert d[:, 0].tolist() == [0, 1, 1, -1, -1] and d[:, 1].tolist() == [1, 1, 1, 1, -1]


def test_identify_cli_records_estimator_and_loss(tmp_path, capsys, outlier_session):
    import json

    from ankle_ocp.formats.session import write_session
    from tests.conftest import run_cli

    p = tmp_path / "s.csv"
    write_session(outlier_session, p)
    out = tmp_path / "m.json"
    rc, so, se = run_cli(["identify", p, "--out", out, "--loss", "cauchy", "--estimator", "paper"], capsys)
    assert rc == 0, se
    fit = json.loads(out.read_text())["fit"]
    assert fit["estimator"] == "paper" and fit["loss"] == "cauchy" and fit["outliers"] == [7]
    rc, so, se = run_cli(["identify", p, "--out", tmp_path / "m2.json"], capsys)
    fit = json.loads((tmp_path / "m2.json").read_text())["fit"]
    assert rc == 0 and fit["estimator"] == "ml" and fit["loss"] == "l2"
