"""Issue 4 evidence (b): a short planned dfpf plan runs to the end on the real firmware under
simavr (hil/emulator) with RMS tracking error <= 0.5 deg and peak <= 1.5 deg; a stop-button press
mid-run soft-stops with exit 3. Real time: keep these short."""
from __future__ import annotations

import gc
import time



import numpy as np
import pytest

from ankle_ocp.model import PatientModel
from ankle_ocp.formats.runlog import read_run_log, tracking_stats
from tests.conftest import run_cli
from ankle_ocp.limits import RigLimits
from ankle_ocp.formats.plan import read_plan, summary_path, write_plan, write_summary

HIDDEN = (12.0, 75.0, 38.0, 26.0)




@pytest.fixture(scope="module")
def dfpf_plan(tmp_path_factory):
    """2 repetitions of dorsi/plantar flexion (8/10 deg) planned for the patient, ~7.8 s."""
    from trajectories.planner import plan_protocol
    from trajectories.protocol import Protocol

    d = tmp_path_factory.mktemp("emu_plan")
    model = PatientModel(*HIDDEN)
    model.save(d / "model.json")
    proto = Protocol.from_dict({"rest_s": 0.3, "rom_deg": {"df": 20, "pf": 50, "inv": 35, "ev": 15},
                                "exercise": [{"kind": "dfpf", "df_deg": 8, "pf_deg": 10, "reps": 2,
                                              "max_speed_dps": 20}]})
    plan = plan_protocol(model, proto, RigLimits())
    plan.summary["model"] = str(d / "model.json")
    write_plan(plan, d / "plan.csv")
    write_summary(plan, summary_path(d / "plan.csv"))
    return d / "plan.csv"


def test_b_plan_runs_on_the_emulator_within_tracking_bounds(emulator_built, dfpf_plan, tmp_path, capsys):
    log = tmp_path / "log.csv"
    rc, out, err = run_cli(["run", dfpf_plan, "--rig", "emulator", "--home", "--confirm", "--sim-axes", ",".join(map(str, HIDDEN)),
                            "--log", log], capsys)
    assert rc == 0, err
    print(out)
    assert "run completed" in out
    lg = read_run_log(log)
    plan = read_plan(dfpf_plan)
    phase = np.array(lg["phase"])
    assert (phase == "plan").sum() == len(plan)
    rms, peak = tracking_stats(lg["tracking_err_deg"][phase != "stop"])
    assert rms <= 0.5 and peak <= 1.5, (rms, peak)
    assert lg["fault"].max() == 0
    # the encoders saw rotation about the TTJ axis only (to within quantisation and servo error)
    assert "off-axis dfpf" in out
    line = next(ln for ln in out.splitlines() if ln.startswith("off-axis dfpf"))
    assert float(line.split("RMS ")[1].split(" deg")[0]) < 0.5
    # absolute-time scheduling: plan rows one period apart on the wall clock, no drift
    t = lg["t_s"][phase == "plan"]
    # (a relative-time scheduler drifts by its overhead on every row, ~0.5 s here; 0.25 s leaves room
    # for a loaded CI host stalling the last rows)
    assert abs((t[-1] - t[0]) - (len(t) - 1) * plan.dt) < 0.25


def test_stop_button_on_the_emulator_soft_stops_exit_3(emulator_built, dfpf_plan, tmp_path):
    from hil.emulator_rig import EmulatorRig
    from hil.executor import RunAborted, run_plan

    limits = RigLimits()
    plan = read_plan(dfpf_plan, limits)
    rig = EmulatorRig(sim_axes=HIDDEN, build=False)

    def press(k, tm):
        if k == 120:
            rig.set_button(True)

    with pytest.raises(RunAborted) as ei:
        run_plan(rig, plan, limits, tmp_path / "log.csv", on_sample=press, echo=None)
    assert "stop_button" in str(ei.value) and ei.value.exit_code == 3
    rep = ei.value.report
    assert 120 < rep.n_streamed < 200
    lg = read_run_log(tmp_path / "log.csv")
    assert int(lg["fault"][-1]) & 0x0004


class _Node:
    __slots__ = ("a", "b")


def _many_objects(at_least_s: float) -> tuple[list, float]:
    """Objects enough that one full collection of the cyclic garbage collector holds this process
    for at least ``at_least_s`` (a large process: the console, the whole test suite), and that time."""
    keep: list = []
    prev = None
    while True:
        for _ in range(1_000_000):
            x = _Node()
            x.a, x.b = prev, [prev]
            prev = x
            keep.append(x)
        t = time.perf_counter()
        gc.collect()
        took = time.perf_counter() - t
        if took >= at_least_s or len(keep) >= 20_000_000:
            return keep, took


@pytest.mark.parametrize("frozen", [True, False], ids=["quiet_gc", "without"])
def test_a_full_garbage_collection_mid_run_does_not_trip_the_firmware_watchdog(emulator_built, dfpf_plan, tmp_path,
                                                                             monkeypatch, frozen):
    """A full collection in a large host process pauses the interpreter longer than the firmware's
    200 ms watchdog; while the rig moves the run's objects are all the collector walks. Without that
    (the control) the same collection mid-run cuts the motors."""
    import contextlib
    import hil.executor
    from hil.emulator_rig import EmulatorRig
    from hil.executor import RunAborted, run_plan

    keep, took = _many_objects(0.35)
    assert took >= 0.35, f"{len(keep)} objects: a full collection took only {took:.3f} s"
    if not frozen:
        monkeypatch.setattr(hil.executor, "quiet_gc", contextlib.nullcontext)
    limits = RigLimits()
    plan = read_plan(dfpf_plan, limits)
    pauses = []

    def collect(k, tm):
        if k == 150:
            t = time.perf_counter()
            gc.collect()
            pauses.append(time.perf_counter() - t)

    rig = EmulatorRig(sim_axes=HIDDEN, build=False)
    if frozen:
        report = run_plan(rig, plan, limits, tmp_path / "log.csv", on_sample=collect, echo=None)
        assert report.completed and not report.fault, report.stop_reason
        assert pauses and pauses[0] < 0.05, pauses
        assert gc.get_freeze_count() == 0                   # unfrozen after the run
    else:
        with pytest.raises(RunAborted) as ei:
            run_plan(rig, plan, limits, tmp_path / "log.csv", on_sample=collect, echo=None)
        assert pauses and pauses[0] > 0.3, pauses
        assert "watchdog" in str(ei.value) or "link lost" in str(ei.value), str(ei.value)
    del keep
