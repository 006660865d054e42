"""Continuous acquisition: a known platform-encoder lag is estimated and compensated."""
import numpy as np

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from hil.continuous import simulate_telemetry
from identification.continuous import compensate, estimate_lag, identify_continuous
from ankle_ocp.formats.pattern import parse_pattern

TRUTH = PatientModel(10.0, 79.0, 42.0, 22.0)


def test_lag_estimated_and_compensated():
    tm, gt = simulate_telemetry(TRUTH, parse_pattern("grid:15:3"), lag_s=0.04, seed=2)
    assert np.all(np.diff(tm.t_s) > 0)
    est = estimate_lag(tm)
    assert abs(est["lag_s"] - 0.04) < 0.005, est
    raw = identify_continuous(tm, lag_s=0.0, max_rows=300)["identification"]
    fixed = identify_continuous(tm, lag_s=est["lag_s"], max_rows=300)["identification"]
    e_raw = max(axis_angle_between_deg(raw.model.ttj_axis(), TRUTH.ttj_axis()),
                axis_angle_between_deg(raw.model.stj_axis(), TRUTH.stj_axis()))
    e_fix = max(axis_angle_between_deg(fixed.model.ttj_axis(), TRUTH.ttj_axis()),
                axis_angle_between_deg(fixed.model.stj_axis(), TRUTH.stj_axis()))
    assert e_fix < 0.25 and e_fix < 0.4 * e_raw, (e_raw, e_fix)
    # interpolation puts phi back on the gimbal timestamps
    c = compensate(tm, 0.04)
    assert np.max(np.abs(c.phi_deg - np.interp(c.t_s, gt["t_s"], gt["phi_deg"]))) < 0.1
