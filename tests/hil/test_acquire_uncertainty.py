"""Rig-acquired sessions report an honest uncertainty (issue: χ²/dof 0.36, true STJ error outside the
95 % cone). Several SimRig acquisitions on the simulated clock, each with its own seed (friction
spread), hidden axes and sub-count shift of the pattern: the empirical RMS axis error must match
the mean predicted ``sd_deg`` and most true axes must lie inside the 95 % cones. The rest offset
past the entry edge is estimated per gimbal by ``identify`` (not assumed), so its mean must come
out near the twin's coast (0.25 count) where the pattern pins it, with an sd well inside the prior's.

Tolerance: with 16 runs the RMS of a 2-D error has a sampling spread of about ±13 % (1 σ), and the
paper pattern's sd itself is scaled by χ²/dof over only 12 degrees of freedom, so ±35 % is the
honest band here (the benchmark, 40 runs per pattern, gives 0.8..1.1). For contrast, moving
straight to each pose and reading it as uniform quantisation (the old behaviour) is far outside it
on the same runs (docs/notes/servo-rest.md)."""
from __future__ import annotations

import time

import numpy as np

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from hil.acquire import acquire
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.formats.session import REST_COMMENT
from ankle_ocp.formats.pattern import parse_pattern
from hil.sim_rig import SimRig
from identification.fit import identify

NOMINAL = np.array([12.0, 75.0, 38.0, 26.0])
RUNS = 16


def _run(seed: int, pattern: np.ndarray) -> dict:
    rng = np.random.default_rng(500 + seed)
    axes = tuple(NOMINAL + rng.uniform(-3.0, 3.0, 4))
    shifted = pattern + rng.uniform(-0.125, 0.125, 2)          # ± half a count
    rig = SimRig(sim_axes=axes, realtime=False, seed=seed)
    s = acquire(rig, shifted, None, echo=None)
    res = identify(s)                                          # the model the session's comments name
    truth = PatientModel(*axes)
    f = res.model.extra["fit"]
    return {"rest": f["weights"]["rest"]["model"], "coast": f["weights"]["rest"].get("coast_counts"),
            "coast_sd": f["weights"]["rest"].get("offset_sd_counts"),
            "chi2dof": f["chi2"] / f["dof"], "comments": s.comments,
            "err": (axis_angle_between_deg(res.model.ttj_axis(), truth.ttj_axis()),
                    axis_angle_between_deg(res.model.stj_axis(), truth.stj_axis())),
            "sd": (res.sd_deg["ttj"], res.sd_deg["stj"]), "ci": (res.ci95_deg["ttj"], res.ci95_deg["stj"])}


def test_rig_acquired_uncertainty_is_calibrated():
    t0 = time.perf_counter()
    pattern = parse_pattern("paper")
    runs = [_run(seed, pattern) for seed in range(RUNS)]
    assert all(REST_COMMENT["edge-outward"] in r["comments"] for r in runs)
    assert all(r["rest"] == "edge-outward" for r in runs)
    # estimated per gimbal, not assumed: θ is pinned by the data (twin: 0.25, sd < 0.08 count, about
    # fraction of the prior's 0.144); the paper pattern pins ψ's offset only weakly (sd ≈ 0.14
    # count), so it stays near the prior (0.25 ± 0.14)
    coast = np.array([r["coast"] for r in runs]).mean(axis=0)
    assert abs(coast[1] - 0.25) < 0.05 and 0.1 < coast[0] < 0.4, coast
    assert np.mean([r["coast_sd"][1] for r in runs]) < 0.08    # data-driven: about half the prior sd
    err = np.array([r["err"] for r in runs])
    sd = np.array([r["sd"] for r in runs])
    ci = np.array([r["ci"] for r in runs])
    rms, mean_sd = np.sqrt(np.mean(err ** 2, axis=0)), sd.mean(axis=0)
    ratio = rms / mean_sd
    inside = (err <= ci).sum(axis=0)
    chi2dof = np.mean([r["chi2dof"] for r in runs])
    print(f"RMS {rms.round(3)} vs sd {mean_sd.round(3)} (ratio {ratio.round(2)}), inside 95 %: {inside}/{RUNS}, "
          f"chi2/dof {chi2dof:.2f}, {time.perf_counter() - t0:.0f} s")
    assert np.all((ratio > 0.65) & (ratio < 1.35)), ratio
    assert np.all(inside >= RUNS - 3), inside                   # Binomial(16, 0.95): P(<= 12) < 1 %
    assert 0.6 < chi2dof < 1.5, chi2dof
    assert np.all(rms < 0.5), rms                               # and small: the paper pattern's CRB is 1.18/0.74 deg


def test_session_names_its_rest_model():
    assert EncoderModel.for_session(["rig_id: sim", REST_COMMENT["edge-outward"]]).rest == "edge-outward"
    assert EncoderModel.for_session([REST_COMMENT["edge-direct"]]).rest == "uniform"
    assert EncoderModel.for_session([]).rest == "uniform"             # simulated and older sessions
    enc = EncoderModel.for_session([REST_COMMENT["edge-outward"]])
    # a gimbal entering count 8 from below rests 0.25 count past the edge at 7.5: true 7.75 counts
    off = enc.rest_offset_deg(np.array([[2.0, -2.0, 1.0], [0.0, 0.0, 0.0]]))
    assert np.allclose(off[:, :2] / 0.25, [[0.25, -0.25], [0.25, 0.25]]) and np.all(off[:, 2] == 0)
    assert enc.sigma_deg()[0] < EncoderModel.paper().sigma_deg()[0] / 5


def test_direct_approach_is_recorded_as_such():
    rig = SimRig(realtime=False, seed=1)
    s = acquire(rig, parse_pattern("grid:10:4"), None, echo=None, approach="direct")
    assert REST_COMMENT["edge-direct"] in s.comments
    assert identify(s).model.extra["fit"]["weights"]["rest"] == {"model": "uniform"}
