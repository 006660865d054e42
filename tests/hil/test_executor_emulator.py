"""Issue 4 evidence (b): a short planned dfpf plan runs to the end on the real firmware under
simavr (hil/emulator) with RMS tracking error <= 0.5 deg and peak <= 1.5 deg; a stop-button press
mid-run soft-stops with exit 3. Real time: keep these short."""
from __future__ import annotations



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
