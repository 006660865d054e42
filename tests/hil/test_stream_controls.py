"""The streaming loop's controls for a front end that runs the motion in a worker thread: a stop
request set from another thread is answered as Ctrl-C is (soft stop, park, the log or session
closed with "stopped by operator"), and the telemetry observer sees every tick, stop and park
included, with the joint angles about the model's axes."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from ankle_ocp.envelope import ModelEnvelope, PopulationEnvelope
from ankle_ocp.formats.plan import read_plan
from ankle_ocp.formats.runlog import read_run_log
from ankle_ocp.formats.session import read_session
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from hil.acquire import acquire
from hil.executor import run_plan
from hil.sim_rig import SimRig
from hil.stream import OPERATOR_STOP, Controls, OperatorStop, TickRow

AXES = (10.0, 79.0, 42.0, 22.0)


def _in_thread(target):
    """Run ``target()`` in a worker thread (as a console would); returns (thread, result box)."""
    box: dict = {}

    def work():
        try:
            box["value"] = target()
        except BaseException as exc:            # noqa: BLE001 - the test inspects it
            box["exc"] = exc

    t = threading.Thread(target=work)
    t.start()
    return t, box


def test_stop_request_from_another_thread_soft_stops_a_run_and_the_observer_sees_every_tick(plan_files, tmp_path):
    plan_path, model_path = plan_files
    limits = RigLimits()
    plan = read_plan(plan_path, limits)
    model = PatientModel.load(model_path)
    rig = SimRig(sim_axes=AXES, realtime=False)
    rows: list[TickRow] = []
    started, stop = threading.Event(), threading.Event()

    def observer(row: TickRow) -> None:
        rows.append(row)
        if row.phase == "plan" and len(rows) > 200 and not started.is_set():
            started.set()
            stop.wait(5)                            # the twin on simulated time waits for the press

    log = tmp_path / "log.csv"
    t, box = _in_thread(lambda: run_plan(rig, plan, limits, log, model=model, echo=None,
                                         envelope=ModelEnvelope(model, Rom(20, 50, 35, 15)),
                                         controls=Controls(stop=stop, observer=observer)))
    assert started.wait(60)
    stop.set()                                  # the console's stop button
    t.join(60)
    assert not t.is_alive()
    exc = box.get("exc")
    assert isinstance(exc, OperatorStop) and str(exc) == OPERATOR_STOP
    report = exc.partial
    assert report.stop_reason == OPERATOR_STOP and not report.completed
    assert 0 < report.n_streamed < len(plan)
    assert report.after_stop == "soft stop, then back to neutral"
    lg = read_run_log(log)
    phase = np.array(lg["phase"])
    assert (phase == "stop").sum() > 5 and (phase == "park").sum() > 20
    assert any(f"stopped: {OPERATOR_STOP}" in c for c in lg.comments)
    assert not rig.enabled and abs(rig.truth()["psi"]) < 0.3 and abs(rig.truth()["theta"]) < 0.3
    # one observed row per logged row, the same poses, the stop and park moves included
    assert len(rows) == len(lg["t_s"])
    assert np.allclose([r.psi_deg for r in rows], lg["psi_deg"], atol=1e-5)
    assert {r.phase for r in rows} >= {"plan", "stop", "park"}
    # joint angles about the model's axes: the dfpf segment moves the foot about the TTJ by about
    # the plan's 8 deg DF, inside the ROM (the envelope's figure of the same tick agrees)
    plan_rows = [r for r in rows if r.phase == "plan"]
    assert all(r.df_deg is not None and r.inv_deg is not None for r in plan_rows)
    assert max(r.df_deg for r in plan_rows) == pytest.approx(8.0, abs=1.0)
    assert all(r.envelope_inside_deg > 0 for r in plan_rows)
    assert all(r.fault == 0 and r.stop is None for r in plan_rows)
    # each motor's current, as the run log has it: a moving motor draws its friction current
    assert np.allclose([r.current_a[0] for r in rows], lg["current_psi_a"], atol=1e-3)
    assert max(max(r.current_a) for r in plan_rows) > 0.1 and not any(r.backoff for r in rows)


def test_stop_request_soft_stops_an_acquisition_and_closes_its_session(tmp_path):
    rig = SimRig(sim_axes=AXES, realtime=False)
    pattern = np.array([[a, b] for a in (-5.0, 0.0, 5.0) for b in (-5.0, 0.0, 5.0)])
    rows: list[TickRow] = []
    stop = threading.Event()
    n_done = []

    def on_sample(i, _tm):
        n_done.append(i)
        if i == 2:
            stop.set()

    out = tmp_path / "s.csv"
    t, box = _in_thread(lambda: acquire(rig, pattern, out, echo=None, on_sample=on_sample,
                                        envelope=PopulationEnvelope(Rom()),
                                        controls=Controls(stop=stop, observer=rows.append)))
    t.join(120)
    exc = box.get("exc")
    assert isinstance(exc, OperatorStop)
    assert len(exc.partial.psi_deg) == 3                  # the samples so far, also in the file
    s = read_session(out)
    assert len(s.psi_deg) == 3
    text = out.read_text()
    assert f"stopped after 3 of 9 samples: {OPERATOR_STOP}" in text and "# complete: 3 samples" in text
    assert {r.phase for r in rows} >= {"move", "settle", "stop", "park"}
    assert all(r.df_deg is None for r in rows)           # no model yet: the population envelope
    assert all(r.envelope_limit in ("DF", "PF", "INV", "EV") for r in rows)
    assert not rig.enabled and abs(rig.truth()["psi"]) < 0.3 and abs(rig.truth()["theta"]) < 0.3
