"""A therapy run's log identified together with the patient's stop-and-go sessions (every run refines
the model), its rows thinned to the distinct readings, and the refinement's typed verdict."""
from __future__ import annotations

import numpy as np
import pytest

from ankle_ocp.encoders import EncoderModel
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.formats.runlog import read_run_log, run_log_session
from ankle_ocp.formats.session import CONTINUOUS
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from hil.acquire import acquire
from hil.executor import run_plan
from hil.sim_rig import SimRig
from identification.combined import distinct_rows, identify_combined
from identification.continuous import rest_directions, telemetry_from_session
from identification.fit import identify
from identification.refinement import DataRelation, RefinementVerdict, refinement
from trajectories.planner import plan_protocol
from trajectories.protocol import Protocol

HIDDEN = (12.0, 75.0, 38.0, 26.0)
#: two short exercises about each axis: enough motion about both for a fit of the run alone
PROTOCOL = {"rest_s": 0.2, "rom_deg": {"df": 20, "pf": 40, "inv": 30, "ev": 15},
            "exercise": [{"kind": "dfpf", "df_deg": 12, "pf_deg": 20, "reps": 2, "max_speed_dps": 20},
                         {"kind": "inev", "inv_deg": 15, "ev_deg": 10, "reps": 2, "max_speed_dps": 15}]}


def _errors(model: PatientModel, truth: PatientModel) -> tuple[float, float]:
    return (axis_angle_between_deg(model.ttj_axis(), truth.ttj_axis()),
            axis_angle_between_deg(model.stj_axis(), truth.stj_axis()))


@pytest.fixture(scope="module")
def patient(tmp_path_factory):
    """A stop-and-go session of the hidden foot, its model, and the log of a run planned with it."""
    d = tmp_path_factory.mktemp("combined")
    rig = SimRig(sim_axes=HIDDEN, realtime=False)
    s1 = acquire(rig, parse_pattern("grid:12:4"), d / "session.csv", echo=None)
    model = identify(s1, EncoderModel.for_session(s1.comments)).model
    plan = plan_protocol(model, Protocol.from_dict(PROTOCOL))
    run_plan(SimRig(sim_axes=HIDDEN, realtime=False), plan, RigLimits(), d / "run_log.csv", model=model, echo=None)
    return s1, model, run_log_session(read_run_log(d / "run_log.csv"))


def test_distinct_rows_keep_every_reading_once():
    t = np.arange(12) * 0.01
    psi = np.array([0, 0, 0, 0.25, 0.25, 0.5, 0.5, 0.5, 0.25, 0.25, 0, 0])
    from identification.continuous import Telemetry
    tm = Telemetry(t, psi, psi * 0.5, np.zeros(12))
    d = rest_directions(tm, 0.25)
    idx = distinct_rows(tm.psi_deg, tm.theta_deg, tm.phi_deg, d, EncoderModel.paper())
    keys = {(psi[i], d[i, 0]) for i in range(12)}
    assert len(idx) == len(keys) < 12
    assert {(psi[i], d[i, 0]) for i in idx} == keys and np.all(np.diff(idx) > 0)


def test_the_run_log_alone_and_with_the_session_recovers_the_axes_within_its_cones(patient):
    s1, model, log = patient
    assert log.header.acquisition == CONTINUOUS
    truth = PatientModel(*HIDDEN)
    alone = identify_combined([log])
    both = identify_combined([s1, log])
    acq = both.model.extra["fit"]["acquisitions"]
    assert [a["mode"] for a in acq] == ["stop-and-go", "continuous"]
    assert acq[1]["rows_used"] < acq[1]["rows_recorded"] / 4          # the distinct readings of a slow foot
    for res in (alone, both):
        # within the model's own cones (every row independent; the reported sandwich cones are 95 % ones,
        # which four checks of one patient miss about one time in five: their coverage is benchmarks/accuracy.py's)
        e, own = _errors(res.model, truth), res.model.extra["fit"]["gauss_newton_ci95_deg"]
        assert e[0] <= own["ttj"] and e[1] <= own["stj"], (e, own, res.ci95_deg)
        assert max(e) < 0.35, e
    # more data: narrower cones than the session's, and its refinement is accepted
    session = identify(s1, EncoderModel.for_session(s1.comments))
    assert both.ci95_deg["ttj"] < session.ci95_deg["ttj"] and both.ci95_deg["stj"] < session.ci95_deg["stj"]
    assert both.refinement is not None and both.refinement.verdict is RefinementVerdict.ACCEPTED
    assert both.model.extra["refinement"]["accepted"] is True


def test_a_model_the_data_disagree_with_is_flagged(patient):
    s1, model, log = patient
    refined = identify_combined([s1, log]).model
    # the previous model's STJ axis 3 of its cones away, with the same covariance
    wrong = PatientModel(model.theta_z_deg, model.theta_y_deg, model.phi_z_deg + 3 * model.stj_ci95_deg,
                         model.phi_y_deg, ttj_ci95_deg=model.ttj_ci95_deg, stj_ci95_deg=model.stj_ci95_deg,
                         extra={"covariance_axes_deg2": model.extra["covariance_axes_deg2"]})
    r = refinement(wrong, refined)
    assert r.verdict is RefinementVerdict.DISAGREES and r.disagrees and not r.accepted
    stj = {c.axis: c for c in r.changes}["stj"]
    assert not stj.within and stj.moved_deg > stj.allowed_deg
    # consistent but wider than before: no better, the previous model stays
    narrow = PatientModel(refined.theta_z_deg, refined.theta_y_deg, refined.phi_z_deg, refined.phi_y_deg,
                          ttj_ci95_deg=refined.ttj_ci95_deg / 2, stj_ci95_deg=refined.stj_ci95_deg / 2)
    assert refinement(narrow, refined, DataRelation.INDEPENDENT).verdict is RefinementVerdict.NOT_BETTER
    with pytest.raises(BadInput):
        refinement(PatientModel(*HIDDEN, side="left"), refined)


def test_every_row_or_the_distinct_readings_agree(patient):
    _, _, log = patient
    a, b = identify_combined([log]), identify_combined([log], all_rows=True)
    assert b.n_samples == len(telemetry_from_session(log).t_s) > a.n_samples
    # the duplicates add no information, only weight: the axes agree well inside the cones
    assert axis_angle_between_deg(a.model.ttj_axis(), b.model.ttj_axis()) < a.ci95_deg["ttj"]
    assert axis_angle_between_deg(a.model.stj_axis(), b.model.stj_axis()) < a.ci95_deg["stj"]


def test_a_sweep_with_the_stop_and_go_sessions_before_it(patient):
    """A staged session's continuous last stage is identified with the stop-and-go stages before it."""
    from hil.continuous import acquire_continuous

    s1, _, _ = patient
    rig = SimRig(sim_axes=HIDDEN, realtime=False, seed=3)
    sweep = acquire_continuous(rig, parse_pattern("grid:10:3"), None, duration_s=12.0, echo=None)
    res = identify_combined([s1, sweep])
    e = _errors(res.model, PatientModel(*HIDDEN))
    assert e[0] <= res.ci95_deg["ttj"] and e[1] <= res.ci95_deg["stj"], (e, res.ci95_deg)
    acq = res.model.extra["fit"]["acquisitions"]
    assert acq[1]["mode"] == "continuous" and acq[1]["lag_estimated"] and abs(acq[1]["lag_s"]) < 0.01
