"""The rig's servo-rest calibration (``ankle-ocp calibrate-rest``, :mod:`hil.rest_calibration`): the
coast prior pooled from identified models, written into RIG.toml, and read back by identify and
design (``--rig``)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ankle_ocp.errors import BadInput
from hil.acquire import acquire
from hil.encoders import EDGE_COAST_PRIOR_SD_COUNTS, EncoderModel
from hil.patterns import parse_pattern
from hil.rest_calibration import (BUILT_IN, MIN_PRIOR_SD_COUNTS, RestEstimate, RestPrior, _data_only, load_rest_prior,
                                  pool_rest_offsets, rest_estimates_from_record, rig_text_with, with_rest_prior)
from hil.sim_rig import SimRig
from identification.fisher import crb, rest_prior_information
from tests.conftest import run_cli
from trajectories.limits import RigLimits

HIDDEN = (12.0, 75.0, 38.0, 26.0)


def _est(coast, sd, rig="r1"):
    return RestEstimate("m.json", rig, np.asarray(coast, float), np.asarray(sd, float))


def test_taking_the_prior_back_out_recovers_what_the_data_said():
    data_mean, data_sd, prior_mean, prior_sd = np.array([0.31, 0.42]), np.array([0.05, 0.2]), 0.25, 0.144
    post_prec = 1 / data_sd ** 2 + 1 / prior_sd ** 2
    post_mean = (data_mean / data_sd ** 2 + prior_mean / prior_sd ** 2) / post_prec
    m, s = _data_only(post_mean, 1 / np.sqrt(post_prec), np.full(2, prior_mean), np.full(2, prior_sd))
    assert np.allclose(m, data_mean) and np.allclose(s, data_sd)
    # a posterior no tighter than its prior: the data said nothing
    m, s = _data_only(np.array([0.25]), np.array([0.144]), np.array([0.25]), np.array([0.144]))
    assert np.isnan(m[0]) and np.isnan(s[0])


def test_pooling_finds_the_mean_and_the_spread_between_sessions():
    rng = np.random.default_rng(3)
    true_mean, true_tau, sd = np.array([0.30, 0.37]), np.array([0.0, 0.06]), 0.03
    ests = [_est(true_mean + true_tau * rng.standard_normal(2) + sd * rng.standard_normal(2), [sd, sd])
            for _ in range(40)]
    prior, detail = pool_rest_offsets(ests)
    assert abs(prior.coast_counts[0] - 0.30) < 0.015 and abs(prior.coast_counts[1] - 0.37) < 0.03
    assert detail["psi"]["between_sd_counts"] < 0.02            # no spread between sessions on psi ...
    assert 0.035 < detail["theta"]["between_sd_counts"] < 0.09  # ... 0.06 on theta
    assert prior.coast_sd_counts[0] == pytest.approx(MIN_PRIOR_SD_COUNTS)   # floored
    assert prior.coast_sd_counts[1] > detail["theta"]["between_sd_counts"]
    assert prior.acquisitions == (40, 40)


def test_a_gimbal_the_sessions_do_not_pin_keeps_the_built_in_prior():
    ests = [_est([0.30 + 0.01 * k, 0.36], [0.6, 0.04]) for k in range(5)]   # psi hardly seen by the data
    prior, detail = pool_rest_offsets(ests)
    assert not detail["psi"]["calibrated"] and prior.coast_counts[0] == BUILT_IN.coast_counts[0]
    assert prior.coast_sd_counts[0] == BUILT_IN.coast_sd_counts[0]
    assert detail["theta"]["calibrated"] and prior.coast_counts[1] == pytest.approx(0.36)
    assert "psi built in" in prior.source
    with pytest.raises(BadInput, match="nothing to calibrate"):
        pool_rest_offsets([_est([0.3, 0.3], [0.6, 0.6])] * 5)
    with pytest.raises(BadInput, match="different rigs"):
        pool_rest_offsets([_est([0.3, 0.3], [0.04, 0.04], "a"), _est([0.3, 0.3], [0.04, 0.04], "b")] * 2)
    with pytest.raises(BadInput, match="outside the half count"):
        pool_rest_offsets([_est([0.7, 0.3], [0.04, 0.04])] * 4)


def test_a_model_without_estimated_rest_offsets_is_refused():
    with pytest.raises(BadInput, match="outward approach"):
        rest_estimates_from_record({"model": "uniform"}, "m.json")
    with pytest.raises(BadInput, match="two numbers per acquisition"):
        rest_estimates_from_record({"model": "edge-outward", "estimated": True, "offset_counts": "x"}, "m.json")


def test_rig_toml_keeps_its_other_tables_and_replaces_an_old_calibration(tmp_path):
    base = ("# our rig\n[gimbal]\nmax_velocity_dps = [20, 20]\n\n[servo_rest]\ncoast_counts = [0.1, 0.1]\n"
            "coast_sd_counts = [0.05, 0.05]\n")
    prior = RestPrior((0.33, 0.37), (0.03, 0.02), (6, 6), "test")
    text = rig_text_with(base, prior, ["calibrated today"])
    assert text.count("[servo_rest]") == 1 and "# our rig" in text and "# calibrated today" in text
    f = tmp_path / "rig.toml"
    f.write_text(text)
    assert RigLimits.load(f).max_velocity_dps == (20.0, 20.0)       # limits still read, [servo_rest] accepted
    back = load_rest_prior(f)
    assert back.coast_counts == (0.33, 0.37) and back.coast_sd_counts == (0.03, 0.02) and back.acquisitions == (6, 6)
    assert load_rest_prior(None) is None
    (tmp_path / "plain.toml").write_text("[gimbal]\n")
    assert load_rest_prior(tmp_path / "plain.toml") is None


@pytest.mark.parametrize("table, field", [
    ("coast_counts = [0.7, 0.3]\ncoast_sd_counts = [0.02, 0.02]", "servo_rest.coast_counts"),
    ("coast_counts = [0.3, 0.3]\ncoast_sd_counts = [0, 0.02]", "servo_rest.coast_sd_counts"),
    ("coast_counts = [0.3]\ncoast_sd_counts = [0.02, 0.02]", "servo_rest.coast_counts"),
    ("coast_counts = [0.3, 0.3]", "servo_rest.coast_sd_counts"),
    ("coast_counts = [0.3, 0.3]\ncoast_sd_counts = [0.02, 0.02]\ncoast = 1", "servo_rest.coast"),
])
def test_a_bad_calibration_table_names_its_field(tmp_path, table, field):
    f = tmp_path / "rig.toml"
    f.write_text(f"[servo_rest]\n{table}\n")
    with pytest.raises(BadInput) as e:
        load_rest_prior(f)
    assert field in str(e.value) and "rig.toml" in str(e.value)


def test_the_calibrated_prior_reaches_the_bound():
    enc = EncoderModel.paper(rest="edge-outward")
    cal = with_rest_prior(enc, RestPrior((0.35, 0.37), (0.03, 0.02)))
    P0, P1 = rest_prior_information(enc), rest_prior_information(cal)
    step = math.radians(enc.gimbal_step_deg)
    assert P0[4, 4] == pytest.approx(1 / (EDGE_COAST_PRIOR_SD_COUNTS * step) ** 2)
    assert P1[4, 4] == pytest.approx(1 / (0.03 * step) ** 2) and P1[5, 5] == pytest.approx(1 / (0.02 * step) ** 2)
    pattern = parse_pattern("paper")
    b0, b1, known = crb(HIDDEN, pattern, enc), crb(HIDDEN, pattern, cal), crb(HIDDEN, pattern, enc, 0)
    # a tighter prior on the rest offsets: a smaller bound, between the built-in prior's and δ known
    for a in ("ttj_sd_deg", "stj_sd_deg"):
        assert getattr(known, a) < getattr(b1, a) < getattr(b0, a)
    assert getattr(b0, "ttj_sd_deg") - getattr(b1, "ttj_sd_deg") > 0.5 * (b0.ttj_sd_deg - known.ttj_sd_deg)


def test_calibrate_identify_and_design_with_the_rig_file(tmp_path, capsys):
    models = []
    for k, pattern in enumerate(("grid:20:5", "grid:16:4", "grid:18:5")):
        s = tmp_path / f"s{k}.csv"
        acquire(SimRig(sim_axes=HIDDEN, realtime=False, seed=10 + k), parse_pattern(pattern), s, echo=None)
        models.append(tmp_path / f"m{k}.json")
        rc, out, err = run_cli(["identify", s, "--out", models[-1]], capsys)
        assert rc == 0, err
    rig = tmp_path / "rig.toml"
    rig.write_text("# clinic rig 2\n[gimbal]\nmax_velocity_dps = [25, 25]\n")
    rc, out, err = run_cli(["calibrate-rest", *models, "--rig", rig, "--out", rig], capsys)
    assert rc == 2 and "--force" in err                                   # never overwrites silently
    rc, out, err = run_cli(["calibrate-rest", *models, "--rig", rig, "--out", rig, "--force"], capsys)
    assert rc == 0, err
    assert "theta coast" in out and "pooled 3 acquisitions" in out
    prior = load_rest_prior(rig)
    # the twin coasts 0.33-0.40 count past the entry edge; the built-in prior says 0.25 +- 0.144
    assert prior.acquisitions[1] == 3 and 0.28 < prior.coast_counts[1] < 0.45 and prior.coast_sd_counts[1] < 0.144
    assert RigLimits.load(rig).max_velocity_dps == (25.0, 25.0) and "# clinic rig 2" in rig.read_text()
    rc, out, err = run_cli(["identify", tmp_path / "s0.csv", "--rig", rig, "--out", tmp_path / "cal.json"], capsys)
    assert rc == 0, err
    rest = json.loads((tmp_path / "cal.json").read_text())["fit"]["weights"]["rest"]
    assert rest["prior_coast_counts"]["mean"][1] == pytest.approx(prior.coast_counts[1], abs=1e-4)
    assert "calibrate-rest" in rest["prior_coast_counts"]["source"] and "calibrate-rest" in out
    rc, out, err = run_cli(["design", "--one-shot", "--duration-s", "12", "--rig", rig, "--no-refine",
                            "--out", tmp_path / "p.csv"], capsys)
    assert rc == 0, err
    assert "calibrate-rest" in (tmp_path / "p.csv").read_text()


def test_calibrate_rest_bad_input_is_exit_2(tmp_path, capsys):
    rc, _, err = run_cli(["calibrate-rest", tmp_path / "missing.json", "--out", tmp_path / "r.toml"], capsys)
    assert rc == 2 and "missing.json" in err and "no such file" in err
    (tmp_path / "bad.json").write_text("{not json")
    rc, _, err = run_cli(["calibrate-rest", tmp_path / "bad.json", "--out", tmp_path / "r.toml"], capsys)
    assert rc == 2 and "bad.json" in err and "line 1" in err
    (tmp_path / "uniform.json").write_text(json.dumps({"fit": {"weights": {"rest": {"model": "uniform"}}}}))
    rc, _, err = run_cli(["calibrate-rest", tmp_path / "uniform.json", "--out", tmp_path / "r.toml"], capsys)
    assert rc == 2 and "uniform.json" in err and "outward approach" in err
    assert not (tmp_path / "r.toml").exists()
    (tmp_path / "rig.toml").write_text("[servo_rest]\ncoast_counts = [0.9, 0.3]\ncoast_sd_counts = [0.02, 0.02]\n")
    rc, _, err = run_cli(["identify", tmp_path / "x.csv", "--rig", tmp_path / "rig.toml", "--out",
                          tmp_path / "m.json"], capsys)
    assert rc == 2
