"""The session as a loop over stages: each next stage designed for the patients the estimate allows,
a stop with its reason, and a continuous final stage whose every pass is as safe as the design."""
from __future__ import annotations

import numpy as np
import pytest

from ankle_ocp.encoders import EDGE_SPREAD_START_COUNTS, EncoderModel
from ankle_ocp.limits import RigLimits
from ankle_ocp.moves import move_duration
from ankle_ocp.rom import Rom
from identification.fisher import AxisPrior
from identification.path_safety import population_path_check, sample_patients
from identification.sequential import estimate_population
from identification.stages import StageKind, StagePolicy, StopReason, next_stage, retrace, sweep_passes

ENC = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=EDGE_SPREAD_START_COUNTS)
#: an estimate after a few stages (deg): its prior (sd x2) as prior_from_model makes it
NARROW = AxisPrior((12.0, 75.0, 38.0, 26.0), (0.5, 0.5, 0.6, 1.2))
DONE = np.array([[-6.0, 4.5], [6.0, -4.5], [9.0, 9.0], [-9.0, -7.5], [3.0, 12.0], [-12.0, 3.0]])


def test_the_session_stops_at_the_target_or_when_the_budget_is_spent():
    lim = RigLimits()
    r = next_stage(NARROW, {"ttj": 0.12, "stj": 0.19}, DONE, 30.0, 4, Rom(), lim, ENC)
    assert r.stop is StopReason.TARGET and not r.proceed and r.poses_deg is None
    r = next_stage(NARROW, {"ttj": 0.3, "stj": 0.9}, DONE, 5.0, 4, Rom(), lim, ENC)
    assert r.stop is StopReason.BUDGET and r.record()["stop"] == "budget spent"


def test_sweep_passes_are_whole_and_fit_the_budget():
    lim = RigLimits()
    P = np.array([[5.0, 0.0], [5.0, 6.0], [-4.0, 6.0], [-4.0, -3.0]])
    out = sweep_passes(P, lim, 30.0)
    assert np.allclose(out[:4], P) and len(out) > len(P)
    ends = [tuple(P[0]), tuple(P[-1])]
    assert tuple(out[-1]) in ends                        # the sweep leaves from an end of the designed tour
    legs = np.vstack([[0.0, 0.0], out, [0.0, 0.0]])
    assert sum(move_duration(a, b, lim, whole_periods=True) for a, b in zip(legs[:-1], legs[1:])) <= 30.0
    assert np.array_equal(sweep_passes(P, lim, 1.0), P)  # too short for more: the one designed pass
    # every move of the passes is a designed move or that move backwards, which retraces it
    r = retrace(out, P, lim)
    assert r["retraces"] and r["moves"] >= 3 and r["max_deviation_deg"] < 1e-9
    assert not retrace(np.vstack([P, P[:1]]), P, lim)["retraces"]       # the last pose straight back to the first
    assert not retrace(P[[0, 2, 1, 3]], P, lim)["retraces"]

@pytest.mark.slow
def test_a_continuous_final_stage_is_safe_along_every_pass_for_the_patients_the_estimate_allows():
    lim, rom = RigLimits(), Rom()
    r = next_stage(NARROW, {"ttj": 0.3, "stj": 0.7}, DONE, 15.0, 4, rom, lim, ENC)
    assert r.proceed and r.budget_s == 15.0
    assert r.kind is StageKind.CONTINUOUS, r.record()
    # chosen because it carries more: its predicted bound below the stop-and-go design's
    assert r.predicted_sd_deg["stj"] < r.alternative_sd_deg["stj"]
    assert len(r.poses_deg) > len(r.design.poses_deg) and len(r.arrival_s) == len(r.poses_deg)
    assert r.sweep_check["retraces"] and r.sweep_check["moves"] > 0 and r.sweep_check["max_deviation_deg"] < 1e-9
    # the passes (reverse legs included), every control period, on 2,000 patients of that population
    # that neither the design nor its check saw
    fresh = sample_patients(estimate_population(NARROW), 2000, [2026, 31])
    c = population_path_check(r.poses_deg, lim, rom, fresh, every=1)
    assert c["beyond"] + c["unreachable"] <= 2, c


@pytest.mark.slow
def test_a_wide_estimate_gets_an_intermediate_stop_and_go_stage():
    wide = AxisPrior((12.0, 75.0, 38.0, 26.0), (2.0, 2.5, 4.0, 9.0))
    r = next_stage(wide, {"ttj": 2.2, "stj": 9.0}, DONE, 45.0, 2, Rom(), RigLimits(), ENC)
    assert r.kind is StageKind.STOP_AND_GO and r.budget_s == StagePolicy().stage_s
    assert r.design.info.population_safety.established


def test_the_stopping_rule_says_why():
    from identification.stages import stop_reason
    assert stop_reason({"ttj": 0.2, "stj": 0.19}, 45.0) is StopReason.TARGET
    assert stop_reason({"ttj": 0.21, "stj": 0.1}, 45.0) is None
    assert stop_reason({"ttj": 0.5, "stj": 0.5}, StagePolicy().min_stage_s - 0.1) is StopReason.BUDGET
    assert stop_reason({"ttj": 0.5, "stj": 0.5}, 45.0, StagePolicy(target_cone_deg=0.6)) is StopReason.TARGET
