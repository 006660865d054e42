"""Identification: the paper's simulation cases, encoder-limited accuracy, honest uncertainty."""
import json

import numpy as np
import pytest

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.simulate import simulate_session
from identification.fit import identify
from tests.conftest import run_cli

PAPER_CASES = [(10.0, 79.0, 42.0, 22.0), (10.0, 90.0, 42.0, 30.0)]


def _line_distance(point, direction, target):
    u = np.asarray(direction) / np.linalg.norm(direction)
    d = np.asarray(target) - np.asarray(point)
    return float(np.linalg.norm(d - u * (d @ u)))


@pytest.mark.parametrize("axes", PAPER_CASES)
def test_exact_data_recovers_axes(axes):
    truth = PatientModel(*axes)
    s, _ = simulate_session(truth, parse_pattern("paper"), EncoderModel.exact())
    res = identify(s, EncoderModel.exact())
    m = res.model
    got = (m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg)
    assert np.allclose(got, axes, atol=1e-3), got
    assert res.solver_status == "Solve_Succeeded"
    # exact readings: χ²/dof ≈ 0 no longer shrinks the sd, which is then the exact model's floor
    # σ = 1e-4 deg per reading mapped through the paper pattern (~0.0035 deg cone)
    assert res.ci95_deg["ttj"] < 0.01


@pytest.mark.parametrize("axes", PAPER_CASES)
def test_paper_encoders_error_within_what_data_allow(axes):
    """With 0.25 deg / 0.088 deg encoders the error is at most what the predicted uncertainty allows."""
    truth = PatientModel(*axes)
    enc = EncoderModel.paper()
    for seed in range(3):
        s, _ = simulate_session(truth, parse_pattern("paper"), enc, seed=seed)
        res = identify(s, enc)
        e_t = axis_angle_between_deg(res.model.ttj_axis(), truth.ttj_axis())
        e_s = axis_angle_between_deg(res.model.stj_axis(), truth.stj_axis())
        # 99.9 % of a 2-D Gaussian lies within 3.7 sigma of the mean
        assert e_t < 3.7 * res.sd_deg["ttj"] and e_s < 3.7 * res.sd_deg["stj"], (e_t, e_s, res.sd_deg)
        assert 0.5 < res.sd_deg["ttj"] < 2.0  # the Cramér-Rao level for this design (1.18 deg)


def test_positions_exact_data_hinge_lines_and_heel(paper_model):
    s, _ = simulate_session(paper_model, parse_pattern("paper"), EncoderModel.exact(), positions=True)
    res = identify(s, EncoderModel.exact(), d_mm=75.0)
    lines = res.lines
    assert _line_distance(lines["ttj_line"]["point_mm"], lines["ttj_line"]["direction"], [0, 75, 0]) < 0.01
    assert _line_distance(lines["stj_line"]["point_mm"], lines["stj_line"]["direction"], [0, 45, 0]) < 0.01
    assert np.allclose(lines["heel_neutral_mm"], [0, 0, 0], atol=0.01)
    assert lines["chain_length_mm"] <= 75.0 + 1e-6
    m = res.model
    assert np.allclose((m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg), (10, 79, 42, 22), atol=1e-3)
    # the reported points are on the identified axes
    ab, bc, cP = m.positions.as_arrays()
    assert _line_distance(ab, m.ttj_axis(), lines["ttj_line"]["point_mm"]) < 1e-6


def test_positions_paper_encoders_within_paper_errors(paper_model):
    """Paper's encoders, exact heel positions: hinge-line errors at the paper's level (0.3 / 1.05 mm).

    Over 20 seeds the TTJ line error has RMS 0.16 mm and max 0.32 mm (one seed above 0.3); the
    test asserts the RMS over 8 seeds against the paper's figures and a loose bound on each run.
    """
    enc = EncoderModel.paper()
    e_b, e_c = [], []
    for seed in range(8):
        s, _ = simulate_session(paper_model, parse_pattern("paper"), enc, seed=seed, positions=True)
        res = identify(s, enc, d_mm=75.0)
        lines = res.lines
        e_b.append(_line_distance(lines["ttj_line"]["point_mm"], lines["ttj_line"]["direction"], [0, 75, 0]))
        e_c.append(_line_distance(lines["stj_line"]["point_mm"], lines["stj_line"]["direction"], [0, 45, 0]))
        assert np.linalg.norm(lines["heel_neutral_mm"]) < 0.1
        assert e_b[-1] < 0.6 and e_c[-1] < 1.05, (e_b, e_c)
    assert np.sqrt(np.mean(np.square(e_b))) < 0.3 and np.sqrt(np.mean(np.square(e_c))) < 1.05, (e_b, e_c)


def test_left_foot_identified_in_anatomical_frame():
    truth = PatientModel(12.0, 75.0, 38.0, 26.0, side="left")
    s, _ = simulate_session(truth, parse_pattern("grid:15:5"), EncoderModel.exact())
    res = identify(s, EncoderModel.exact(), side="left")
    m = res.model
    assert np.allclose((m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg), (12, 75, 38, 26), atol=1e-3)
    # as a right foot, the same data would give mirrored axes far from the truth
    wrong = identify(s, EncoderModel.exact(), side="right").model
    assert axis_angle_between_deg(wrong.stj_axis(), truth.stj_axis()) > 10


def test_canonical_representative_and_json_round_trip(tmp_path):
    truth = PatientModel(-5.0, 95.0, 50.0, 35.0)
    s, _ = simulate_session(truth, parse_pattern("grid:15:5"), EncoderModel.exact())
    m = identify(s, EncoderModel.exact()).model
    assert -90 <= m.theta_z_deg <= 90 and -90 <= m.phi_z_deg <= 90
    assert np.allclose((m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg), (-5, 95, 50, 35), atol=1e-3)
    m.save(tmp_path / "m.json")
    d = json.loads((tmp_path / "m.json").read_text())
    assert d["schema"] == "ankle-ocp/model/1" and len(d["samples"]) == s.n
    assert d["fit"]["n_samples"] == s.n and d["ttj"]["ci95_deg"] == pytest.approx(m.ttj_ci95_deg)
    m2 = PatientModel.load(tmp_path / "m.json")
    assert m2.theta_y_deg == pytest.approx(m.theta_y_deg) and m2.side == "right"


@pytest.mark.parametrize("estimator", ["ml", "paper"])
def test_monte_carlo_error_matches_predicted_sd(estimator):
    """Users can trust ci95_deg: empirical RMS axis error vs predicted standard deviation, ±25 %."""
    truth = PatientModel(10.0, 79.0, 42.0, 22.0)
    enc = EncoderModel.paper()
    errs, preds = {"ttj": [], "stj": []}, {"ttj": [], "stj": []}
    inside = 0
    seeds = range(40)
    for seed in seeds:
        s, _ = simulate_session(truth, parse_pattern("grid:15:5"), enc, seed=seed)
        res = identify(s, enc, estimator=estimator)
        for k, true_axis, est_axis in (("ttj", truth.ttj_axis(), res.model.ttj_axis()),
                                        ("stj", truth.stj_axis(), res.model.stj_axis())):
            e = axis_angle_between_deg(true_axis, est_axis)
            errs[k].append(e)
            preds[k].append(res.sd_deg[k])
            inside += e <= res.ci95_deg[k]
    for k in ("ttj", "stj"):
        emp = np.sqrt(np.mean(np.square(errs[k])))
        pred = np.sqrt(np.mean(np.square(preds[k])))
        assert abs(emp / pred - 1) < 0.25, (k, emp, pred)
    assert inside / (2 * len(seeds)) > 0.85  # ~95 % of true axes inside the reported cones


def test_identify_cli_writes_model_and_summary(tmp_path, capsys):
    sess = tmp_path / "s.csv"
    rc, out, err = run_cli(["simulate", "--axes", "10,79,42,22", "--positions", "--out", sess], capsys)
    assert rc == 0, err
    rc, out, err = run_cli(["identify", sess, "--out", tmp_path / "m.json", "--d-mm", "75"], capsys)
    assert rc == 0, err
    assert "TTJ" in out and "95%" in out and "subtalar inclination" in out and "16 samples" in out
    d = json.loads((tmp_path / "m.json").read_text())
    assert "positions" in d and d["positions"]["d_mm"] == 75.0
    # python -m works too
    import subprocess, sys
    r = subprocess.run([sys.executable, "-m", "ankle_ocp", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "identify" in r.stdout


def _sim(tmp_path, capsys, *extra):
    sess = tmp_path / "s.csv"
    rc, out, err = run_cli(["simulate", "--axes", "10,79,42,22", "--out", sess, "--force", *extra], capsys)
    assert rc == 0, err
    return sess


def test_degenerate_psi_zero_refused(tmp_path, capsys):
    sess = tmp_path / "s.csv"
    lines = ["psi_deg,theta_deg,phi_deg"]
    from ankle_ocp.chain import ChainModel, solve_chain
    chain = ChainModel.from_patient(PatientModel(10, 79, 42, 22))
    data = chain.create_data()
    for th in np.linspace(-15, 15, 12):
        lines.append(f"0,{th:.4f},{solve_chain(chain, data, 0, th).phi_deg:.4f}")
    sess.write_text("\n".join(lines) + "\n")
    rc, out, err = run_cli(["identify", sess, "--out", tmp_path / "m.json"], capsys)
    assert rc == 3 and "outer gimbal" in err and not (tmp_path / "m.json").exists()


def test_degenerate_too_few_samples(tmp_path, capsys):
    sess = tmp_path / "s.csv"
    sess.write_text("psi_deg,theta_deg,phi_deg\n10,10,11.7\n-10,10,10.7\n10,-10,-9\n")
    rc, out, err = run_cli(["identify", sess, "--out", tmp_path / "m.json"], capsys)
    assert rc == 3 and "at least 4" in err


def test_degenerate_radians_refused(tmp_path, capsys):
    sess = _sim(tmp_path, capsys)
    import csv
    rows = list(csv.reader(l for l in sess.read_text().splitlines() if not l.startswith("#")))
    text = "psi_deg,theta_deg,phi_deg\n" + "\n".join(",".join(f"{np.radians(float(x)):.6f}" for x in r) for r in rows[1:]) + "\n"
    sess.write_text(text)
    rc, out, err = run_cli(["identify", sess, "--out", tmp_path / "m.json"], capsys)
    assert rc == 3 and "radians" in err
