"""The current limit is a layer of its own: with the host's envelope and model check switched off,
a wrong zero (8 deg) or a wrong model (another patient's, the other foot's) that drives the foot
into its real range of motion is stopped by the firmware's current limit alone, the foot at most
2 deg past its ROM, and the back-off unloads it (twin and the real firmware under simavr). A
motion in free space never trips it (``false_trips`` below, counted over the suite by
tests/conftest.py, and a long simulated therapy). The host's model check stops the issue's wrong
foot within about a second, and no stop or park after a breach takes the foot further past the
ROM than the stop's quickest brake (docs/safety.md H30, H31)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ankle_ocp.chain import ChainModel, joint_jacobian, solve_chain
from ankle_ocp.consistency import ModelConsistency
from ankle_ocp.envelope import ModelEnvelope
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, rig_axes
from ankle_ocp.rom import Rom
from hil.base import DEFAULT_CURRENT_LIMIT_A
from hil.emulator_rig import EmulatorRig
from hil.executor import RunAborted, run_plan
from hil.sim_rig import SimRig
from hil.stream import Controls, TickRow
from hil.twin import plant as PL
from tests.helpers import track_truth
from trajectories.planner import plan_protocol
from trajectories.protocol import Protocol

TRUE = (10.0, 79.0, 42.0, 22.0)
#: the foot's real ROM: the default protocol's
FOOT = Rom(20.0, 50.0, 35.0, 15.0)
#: a short therapy: DF/PF and IN/EV to the default protocol's amplitudes, two repetitions each
SHORT = Protocol.from_dict({"rest_s": 0.5, "rom_deg": {"df": 20, "pf": 50, "inv": 35, "ev": 15},
                            "exercise": [{"kind": "dfpf", "df_deg": 15, "pf_deg": 30, "reps": 2, "max_speed_dps": 20},
                                         {"kind": "inev", "inv_deg": 20, "ev_deg": 10, "reps": 2, "max_speed_dps": 15}]})
#: a foot stiffer than its model says: its real ROM ends where the exercises do, or before
TIGHT = Rom(15.0, 30.0, 20.0, 10.0)
TIGHTER = Rom(12.0, 25.0, 16.0, 8.0)


def limit_moment_nm(axes, side: str, psi: float, theta: float, joint: int, gimbal: int) -> float:
    """The joint moment that the current limit holds the foot at, at this pose: the limit's gimbal
    torque through the worm, (Kt·I − Coulomb)·N·η, over that gimbal's share of the joint (Jᵀ)."""
    chain = ChainModel.from_patient(PatientModel(*axes, side=side), with_positions=False)
    pose = solve_chain(chain, chain.create_data(), psi, theta)
    torque = (PL.K_T * DEFAULT_CURRENT_LIMIT_A - PL.TC_COULOMB) * PL.GEAR * PL.WORM_EFFICIENCY
    return torque / abs(joint_jacobian(chain, pose)[joint, gimbal])


def _figures(seen: list[dict], box) -> dict:
    """From the twin's truth: the furthest past the ROM (deg), where, the peak passive moment, and
    the moment left once the back-off ended (the first instant the motors are off after it)."""
    ex = np.array([max(box[0][0] - t["alpha"], t["alpha"] - box[0][1], box[1][0] - t["beta"], t["beta"] - box[1][1])
                   for t in seen])
    k = int(np.argmax(ex))
    moment = np.array([max(abs(t["m_alpha"]), abs(t["m_beta"])) for t in seen])
    back = [i for i, t in enumerate(seen) if t["backoff"]]
    after = next((moment[i] for i in range(back[-1], len(seen)) if seen[i]["duty_psi"] == seen[i]["duty_theta"] == 0.0),
                 math.nan) if back else math.nan
    joint = 0 if abs(seen[k]["m_alpha"]) >= abs(seen[k]["m_beta"]) else 1
    return {"excess": float(ex[k]), "at": seen[k], "moment": float(moment.max()), "after": float(after),
            "joint": joint, "end": seen[-1]}


def _case(case: str):
    """A motion into the foot's real ROM: (foot axes, side, model, foot ROM, start: the wrong zero)."""
    axes, side, model, start = TRUE, "right", PatientModel(*TRUE), (0.0, 0.0)
    foot = FOOT
    if case.startswith("zero "):                  # zeroed 8 deg off neutral: every command 8 deg further
        start = {"zero psi +8": (8.0, 0.0), "zero theta +8": (0.0, 8.0), "zero theta -8": (0.0, -8.0)}[case]
    elif case == "wrong model":                   # another patient's axes, and a foot tighter than believed
        model, foot = PatientModel(14.0, 72.0, 35.0, 28.0), TIGHTER
    else:                                         # the issue's: a left foot's model on its mirror image
        axes, model, foot = (9.0, 76.0, 55.0, 20.0), PatientModel(9.0, 76.0, 55.0, 20.0, side="left"), TIGHT
    return axes, side, model, foot, start


#: SHORT at the rig's own speed (30 deg/s binds): the plan's end-range speed, not the exercise's, meets the foot
FAST = Protocol.from_dict({"rest_s": 0.5, "rom_deg": {"df": 20, "pf": 50, "inv": 35, "ev": 15},
                           "exercise": [{"kind": "dfpf", "df_deg": 15, "pf_deg": 30, "reps": 2, "max_speed_dps": 60},
                                        {"kind": "inev", "inv_deg": 20, "ev_deg": 10, "reps": 2, "max_speed_dps": 60}]})


@pytest.mark.trips
@pytest.mark.parametrize("case,protocol", [("zero psi +8", SHORT), ("zero theta -8", SHORT), ("wrong model", SHORT),
                                           ("wrong foot", SHORT), ("zero psi +8", FAST), ("wrong foot", FAST)],
                         ids=["zero psi +8", "zero theta -8", "wrong model", "wrong foot", "zero psi +8, fast",
                              "wrong foot, fast"])
def test_the_current_limit_alone_stops_a_motion_into_the_real_rom_on_the_twin(case, protocol):
    """Envelope and model check off: only the firmware's current limit and the foot remain."""
    axes, side, model, foot, start = _case(case)
    plan = plan_protocol(model, protocol, RigLimits())
    rig = SimRig(sim_axes=axes, side=side, realtime=False, foot_rom=foot, start_deg=start)
    seen = track_truth(rig, 0.002)
    with pytest.raises(RunAborted, match="backed off the (psi|theta) gimbal") as ei:
        run_plan(rig, plan, RigLimits(), None, echo=None, zero=True)
    f = _figures(seen, rig.plant._box)
    gimbal = 0 if "psi gimbal" in str(ei.value) else 1
    true_pose = (f["at"]["psi"], f["at"]["theta"])
    m_eq = limit_moment_nm(axes, side, *true_pose, f["joint"], gimbal)
    print(f"\n[limit] twin, {case}: {f['excess']:.2f} deg past the ROM, peak moment {f['moment']:.2f} N m "
          f"(the limit's equivalent there {m_eq:.2f} N m), {f['after']:.2f} N m after the back-off; "
          f"{ei.value.report.after_stop}")
    assert f["excess"] <= 2.0
    # under the limit's equivalent: the firmware's brake caps the drive before the current reaches
    # the limit, so the drive's inertia does not carry the foot past it (docs/safety.md H30)
    assert f["moment"] < m_eq
    assert f["after"] < 0.25 * f["moment"]          # the back-off unloads the foot
    assert "back to neutral" in ei.value.report.after_stop   # the rig's neutral: where it was zeroed
    assert abs(f["end"]["psi"] - start[0]) < 0.5 and abs(f["end"]["theta"] - start[1]) < 0.5


def test_the_model_check_stops_the_wrong_foot_within_a_second_and_the_stop_goes_no_further(plan_files):
    """The issue's case: a left foot's model and plan run on its mirror image. The envelope and the
    current limit are on; the model check stops it; during the stop and the park the foot gets no
    further past the ROM (about the model's axes, and really) than the quickest stop allows."""
    model = PatientModel(9.0, 76.0, 55.0, 20.0, side="left", ttj_ci95_deg=0.3, stj_ci95_deg=1.5)
    proto = Protocol.load(None)
    plan = plan_protocol(model, proto, RigLimits())
    env = ModelEnvelope(model, proto.rom)
    rig = SimRig(sim_axes=(9.0, 76.0, 55.0, 20.0), side="right", realtime=False, foot_rom=proto.rom)
    seen = track_truth(rig, 0.005)
    rows: list[TickRow] = []
    with pytest.raises(RunAborted, match="the foot does not move as model model.json predicts") as ei:
        run_plan(rig, plan, RigLimits(), None, echo=None, envelope=env, consistency=ModelConsistency(model, "model.json"),
                 controls=Controls(observer=rows.append))
    stop_k = next(k for k, r in enumerate(rows) if r.stop is not None)
    t_stop = rows[stop_k].t_s
    past = np.array([-r.envelope_inside_deg for r in rows])          # about the model's axes, measured
    after = past[stop_k:].max()
    box = rig.plant._box
    true_ex = max(max(box[0][0] - t["alpha"], t["alpha"] - box[0][1], box[1][0] - t["beta"], t["beta"] - box[1][1])
                  for t in seen)
    print(f"\n[model] wrong foot: stopped at t = {t_stop:.2f} s of the run ({ei.value.report.n_streamed} of "
          f"{len(plan)} samples); about the model's axes {past[stop_k]:.2f} deg at the stop, at most {after:.2f} deg "
          f"during the stop and park; the true foot at most {true_ex:.2f} deg past its ROM; "
          f"{ei.value.report.after_stop}")
    assert t_stop < 3.0 and "back to neutral" in ei.value.report.after_stop
    assert after <= past[stop_k] + 0.5 and true_ex <= 0.0


@pytest.mark.trips
@pytest.mark.parametrize("case,seeds", [("zero theta +8", (1, 5, 9, 10)), ("zero theta -8", (1, 2, 3, 4)),
                                        ("wrong model", (1, 2, 3, 4)), ("zero psi +8", (2, 5, 7, 10))])
def test_the_current_limit_alone_stops_it_on_the_twin_when_the_host_streams_late(case, seeds):
    """The same with half the host's setpoints late (5 ms mean, in order): the joint moment stays under
    the limit's equivalent. Zero theta +8 with late seeds 5 and 9: halted by the foot after the brake, its
    servo pushed on with the cap back up and the current under the limit (safety H51); seeds 1 and 10: the
    command caught the late stream up faster than the plan into the foot (H49). Zero psi +8: the seeds
    that went over before the plan slowed toward the ROM's ends (H56; benchmarks/README.md)."""
    axes, side, model, foot, start = _case(case)
    plan = plan_protocol(model, SHORT, RigLimits())
    worst = []
    for seed in seeds:
        rig = SimRig(sim_axes=axes, side=side, realtime=False, foot_rom=foot, start_deg=start)
        rig.late_setpoints(0.005, seed)
        seen = track_truth(rig, 0.002)
        with pytest.raises(RunAborted, match="backed off the (psi|theta) gimbal") as ei:
            run_plan(rig, plan, RigLimits(), None, echo=None, zero=True)
        f = _figures(seen, rig.plant._box)
        gimbal = 0 if "psi gimbal" in str(ei.value) else 1
        m_eq = limit_moment_nm(axes, side, f["at"]["psi"], f["at"]["theta"], f["joint"], gimbal)
        worst.append((f["moment"] / m_eq, f["excess"]))
        assert f["excess"] <= 2.0 and f["moment"] < m_eq, (seed, f["moment"], m_eq)
    print(f"\n[limit] twin, {case}, the host late: peak moment {min(w[0] for w in worst):.2f}-"
          f"{max(w[0] for w in worst):.2f} of the limit's equivalent, at most {max(w[1] for w in worst):.2f} deg past the ROM")


def test_free_motion_never_trips_the_limit_over_a_long_therapy():
    """The default protocol (212 s, all three exercises) on three twins with the unit spread and
    backlash: no back-off, no sense fault; the highest current stays under the limit with margin."""
    proto = Protocol.load(None)
    model = PatientModel(*TRUE)
    plan = plan_protocol(model, proto, RigLimits())
    peaks = []
    for seed in (1, 2, 3):
        rig = SimRig(realtime=False, seed=seed, backlash_deg=0.3, foot_rom=FOOT)
        report = run_plan(rig, plan, RigLimits(), None, echo=None, envelope=ModelEnvelope(model, FOOT),
                          consistency=ModelConsistency(model))
        assert report.completed and rig.firmware.overloads == 0 and not rig.fault
        peaks.append(max(rig.firmware.peak_ma) / 1000.0)
    print(f"\n[limit] free motion, 3 x {plan.duration:.0f} s: peak motor current {max(peaks):.3f} A (per ms, the "
          f"firmware's estimate) against the limit {DEFAULT_CURRENT_LIMIT_A:g} A; limiter over it for "
          f"{rig.firmware.over_ms} ms")
    assert max(peaks) < 0.85 * DEFAULT_CURRENT_LIMIT_A


@pytest.mark.trips
@pytest.mark.parametrize("case", ["zero psi +8", "wrong foot"])
def test_the_current_limit_alone_stops_it_on_the_real_firmware(emulator_built, case):
    """The same on the firmware under simavr (its ADC fed by the emulator's sense circuit)."""
    if case == "zero psi +8":
        axes, side, model, foot, start = TRUE, "right", PatientModel(*TRUE), FOOT, (8.0, 0.0)
    else:
        axes, side, model, foot, start = ((9.0, 76.0, 55.0, 20.0), "right", PatientModel(9.0, 76.0, 55.0, 20.0, side="left"),
                                          TIGHT, (0.0, 0.0))
    plan = plan_protocol(model, SHORT, RigLimits())
    rig = EmulatorRig(sim_axes=rig_axes(axes, side), side=side, foot_rom=foot, start_deg=start)
    seen: list[dict] = []
    import threading
    import time
    done = threading.Event()

    def poll():
        while not done.is_set():
            try:
                seen.append(rig.truth())
            except Exception:                                           # noqa: BLE001 - closed
                return
            time.sleep(0.004)

    rig.connect()
    th = threading.Thread(target=poll, daemon=True)
    th.start()
    try:
        with pytest.raises(RunAborted, match="backed off the (psi|theta) gimbal") as ei:
            run_plan(rig, plan, RigLimits(), None, echo=None, zero=True)
    finally:
        done.set()
        th.join(timeout=2.0)
    box = SimRig(sim_axes=axes, side=side, realtime=False, foot_rom=foot).plant._box
    for t in seen:
        t["backoff"] = 0.0                          # (the emulator's truth has no such field; the firmware's is in telemetry)
    f = _figures(seen, box)
    gimbal = 0 if "psi gimbal" in str(ei.value) else 1
    m_eq = limit_moment_nm(axes, side, f["at"]["psi"], f["at"]["theta"], f["joint"], gimbal)
    end = f["end"]
    print(f"\n[limit] emulator, {case}: {f['excess']:.2f} deg past the ROM, peak moment {f['moment']:.2f} N m (the "
          f"limit's equivalent there {m_eq:.2f} N m); {ei.value.report.after_stop}; at the end "
          f"{max(abs(end['m_alpha']), abs(end['m_beta'])):.2f} N m")
    # under the limit's equivalent on the real firmware too: the plan meets the foot slowly (H56) and the
    # brake caps the drive (H30); measured 0.60-0.82 of it in these two cases (benchmarks/README.md
    # "end-range speed"; 0.87-1.03 for zero psi +8 with plans that do not slow toward the ends)
    assert f["excess"] <= 2.0 and f["moment"] < m_eq
    assert "back to neutral" in ei.value.report.after_stop and end["m_alpha"] == end["m_beta"] == 0.0


@pytest.mark.trips
@pytest.mark.parametrize("push", [-90, 90])
def test_a_back_off_reverses_the_servos_push_even_when_the_cap_has_taken_the_duty_to_zero(push):
    """The back-off's direction is the servo's demand: a gimbal held at the limit with its duty
    capped to 0 is backed away from the foot, not further into it (firmware startBackoff, the same line)."""
    from hil.twin import firmware as F
    fw = F.Firmware(lambda i: 0)
    fw.enabled = True
    fw.bnd_q8 = [[-160 * 256, 160 * 256], [-160 * 256, 160 * 256]]
    theta = fw.axes[1]
    theta.demand, theta.duty = push, 0
    fw._start_backoff(1, (0, 0))
    for _ in range(200):
        fw.control_tick()
    moved = theta.cmd_q16 / 65536
    assert moved * push < 0 and abs(moved) > 2, moved      # 200 ms at 5 deg/s: 4 counts away from the push


@pytest.mark.trips
@pytest.mark.parametrize("tripped", [0, 1])
def test_at_a_back_off_the_other_gimbal_stops_where_it_is_not_at_its_command(tripped):
    """The other gimbal's command, running 2 deg ahead of it at 20 deg/s when one gimbal trips, is set
    where the gimbal is measured: it does not go on into the joint the tripped one backs out of
    (firmware 0.5.0 startBackoff, the same lines; before, it went on the 8 counts to its command)."""
    from hil.twin import firmware as F
    fw = F.Firmware(lambda i: 0)
    fw.enabled = True
    fw.bnd_q8 = [[-160 * 256, 160 * 256], [-160 * 256, 160 * 256]]
    other = fw.axes[tripped ^ 1]
    other.cmd_q16, other.vel_q16 = 8 * 65536, 80 * 65536 // 1000     # 2 deg ahead of count 0, moving at 20 deg/s
    other.target_q8 = other.ref_prev_q8 = 8 * 256
    fw.axes[tripped].demand = 90
    fw._start_backoff(tripped, (0, 0))
    for _ in range(200):
        fw.control_tick()
    assert abs(other.cmd_q16) < 65536 // 2, other.cmd_q16 / 65536
