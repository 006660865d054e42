"""The motor-current layer (issue 28): the current limit alone against a wrong zero and a wrong
model (the host's envelope and model check off), free motion over long therapies (false trips),
the issue's wrong-foot case with every check on, and the ``rom`` assessment's error against the
twin's true ROM over simulated patients. Twin (fast) and the real firmware under simavr.

    .venv/bin/python benchmarks/current_limit.py [--patients 12] [--therapies 5] [--late-seeds 10] [--no-emulator]
                                                 [--end-range-only]

Figures: the twin's and the emulator's plant truth (joint angles past the foot's own ROM, the
tissues' moment), the firmware's own telemetry (currents, back-off). The limit's equivalent is the
joint moment the current limit holds statically at the stop pose: (Kt·I − Coulomb)·N·η over the
tripping gimbal's share of the joint (the chain's Jacobian).
"""
from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ankle_ocp.anatomy import AXIS_PRIOR_MEAN_DEG, AXIS_PRIOR_SD_DEG  # noqa: E402
from ankle_ocp.chain import ChainModel, joint_jacobian, solve_chain  # noqa: E402
from ankle_ocp.consistency import ModelConsistency  # noqa: E402
from ankle_ocp.envelope import ModelEnvelope  # noqa: E402
from ankle_ocp.limits import RigLimits  # noqa: E402
from ankle_ocp.model import PatientModel, rig_axes  # noqa: E402
from ankle_ocp.rom import Rom  # noqa: E402
from hil.base import DEFAULT_CURRENT_LIMIT_A  # noqa: E402
from hil.emulator_rig import EmulatorRig  # noqa: E402
from hil.executor import RunAborted, run_plan  # noqa: E402
from hil.rom_assess import assess_rom  # noqa: E402
from hil.sim_rig import SimRig  # noqa: E402
from hil.twin import plant as PL  # noqa: E402
from trajectories.planner import plan_protocol  # noqa: E402
from trajectories.protocol import Protocol  # noqa: E402

TRUE = (10.0, 79.0, 42.0, 22.0)
LEFT = (9.0, 76.0, 55.0, 20.0)
FOOT = Rom(20.0, 50.0, 35.0, 15.0)
SHORT = Protocol.from_dict({"rest_s": 0.5, "rom_deg": {"df": 20, "pf": 50, "inv": 35, "ev": 15},
                            "exercise": [{"kind": "dfpf", "df_deg": 15, "pf_deg": 30, "reps": 2, "max_speed_dps": 20},
                                         {"kind": "inev", "inv_deg": 20, "ev_deg": 10, "reps": 2, "max_speed_dps": 15}]})
CASES = [  # name, foot axes, foot side, model, foot ROM, start (the wrong zero)
    ("zero psi +8", TRUE, "right", PatientModel(*TRUE), FOOT, (8.0, 0.0)),
    ("zero psi -8", TRUE, "right", PatientModel(*TRUE), FOOT, (-8.0, 0.0)),
    ("zero theta +8", TRUE, "right", PatientModel(*TRUE), FOOT, (0.0, 8.0)),
    ("zero theta -8", TRUE, "right", PatientModel(*TRUE), FOOT, (0.0, -8.0)),
    ("another patient's model", TRUE, "right", PatientModel(14.0, 72.0, 35.0, 28.0), Rom(12.0, 25.0, 16.0, 8.0), (0.0, 0.0)),
    ("the left model on the right foot", LEFT, "right", PatientModel(*LEFT, side="left"), Rom(15.0, 30.0, 20.0, 10.0),
     (0.0, 0.0)),
]


def _excess(t: dict, box) -> float:
    return max(box[0][0] - t["alpha"], t["alpha"] - box[0][1], box[1][0] - t["beta"], t["beta"] - box[1][1])


def _limit_moment(axes, side, psi, theta, joint, gimbal) -> float:
    chain = ChainModel.from_patient(PatientModel(*axes, side=side), with_positions=False)
    jac = joint_jacobian(chain, solve_chain(chain, chain.create_data(), psi, theta))
    return (PL.K_T * DEFAULT_CURRENT_LIMIT_A - PL.TC_COULOMB) * PL.GEAR * PL.WORM_EFFICIENCY / abs(jac[joint, gimbal])


class _Poll:
    """The emulator's truth every 4 ms of wall time, from a thread."""

    def __init__(self, rig):
        self.rig, self.seen, self._stop = rig, [], threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            try:
                self.seen.append(self.rig.truth())
            except Exception:                          # noqa: BLE001 - closed
                return
            time.sleep(0.004)

    def __enter__(self):
        self._th.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._th.join(timeout=2.0)


def limit_alone(emulator: bool) -> None:
    print("\nThe current limit alone (envelope and model check off), the short therapy (DF/PF, IN/EV to the "
          f"default protocol's amplitudes), limit {DEFAULT_CURRENT_LIMIT_A:g} A:")
    print(f"{'case':34s} {'rig':9s} {'stopped by':26s} {'run s':>8s} {'past ROM deg':>12s} {'peak N m':>9s} "
          f"{'limit eq N m':>12s} {'peak/eq':>7s} {'after back-off':>14s}")
    for name, axes, side, model, foot, start in CASES:
        plan = plan_protocol(model, SHORT, RigLimits())
        for kind in (("twin", "emulator") if emulator else ("twin",)):
            if kind == "twin":
                rig = SimRig(sim_axes=axes, side=side, realtime=False, foot_rom=foot, start_deg=start)
                seen: list[dict] = []
                rig.at(0.0, lambda r: (seen.append(r.truth()), r.after(0.002, lambda q: _look(q, seen))))
            else:
                rig = EmulatorRig(sim_axes=rig_axes(axes, side), side=side, foot_rom=foot, start_deg=start)
                rig.connect()
            box = SimRig(sim_axes=axes, side=side, realtime=False, foot_rom=foot).plant._box
            poll = _Poll(rig) if kind == "emulator" else None
            why, t_stop = "completed", math.nan
            try:
                if poll is not None:
                    poll.__enter__()
                try:
                    rep = run_plan(rig, plan, RigLimits(), None, echo=None, zero=True)
                except RunAborted as exc:
                    rep = exc.report
                    why = "back-off " + ("psi" if "psi gimbal" in str(exc) else "theta") if "backed off" in str(exc) \
                        else str(exc)[:26]
                t_stop = rep.run_time_s if why != "completed" else math.nan
            finally:
                if poll is not None:
                    poll.__exit__()
                    seen = poll.seen
            excess, moment, eq = _contact(seen, box, why, axes, side)
            end = seen[-1]
            print(f"{name:34s} {kind:9s} {why:26s} {t_stop:8.2f} {excess:12.2f} {moment:9.2f} {eq:12.2f} "
                  f"{moment / eq:7.2f} {max(abs(end['m_alpha']), abs(end['m_beta'])):11.2f} N m")


FAST = Protocol.from_dict({"rest_s": 0.5, "rom_deg": {"df": 20, "pf": 50, "inv": 35, "ev": 15},
                           "exercise": [{"kind": "dfpf", "df_deg": 15, "pf_deg": 30, "reps": 2, "max_speed_dps": 60},
                                        {"kind": "inev", "inv_deg": 20, "ev_deg": 10, "reps": 2, "max_speed_dps": 60}]})


def end_range_peer() -> None:
    """The planner's end-range speed (safety H56) against the same plans without it, on the twin:
    the contacts' peak moment, the short therapy and the same at the rig's own speed; the cost in time."""
    print("\nThe end-range speed (plans slow toward the ROM's ends) against plans without it, the twin, "
          "the current limit alone, peak / the limit's equivalent:")
    print(f"{'case':34s} {'short':>6s} {'no slowing':>10s} {'fast':>6s} {'no slowing':>10s}")
    for name, axes, side, model, foot, start in CASES:
        if start == (-8.0, 0.0):
            continue                                   # moves away from the ROM: no contact
        row = []
        for proto in (SHORT, FAST):
            for er in ("on", None):
                plan = plan_protocol(model, proto, RigLimits(), **({} if er == "on" else {"end_range": None}))
                rig = SimRig(sim_axes=axes, side=side, realtime=False, foot_rom=foot, start_deg=start)
                seen: list[dict] = []
                rig.at(0.0, lambda r: (seen.append(r.truth()), r.after(0.002, lambda q: _look(q, seen))))
                why = "completed"
                try:
                    run_plan(rig, plan, RigLimits(), None, echo=None, zero=True)
                except RunAborted as exc:
                    why = "back-off " + ("psi" if "psi gimbal" in str(exc) else "theta") if "backed off" in str(exc) \
                        else "other"
                _, moment, eq = _contact(seen, rig.plant._box, why, axes, side)
                row.append(moment / eq)
        print(f"{name:34s} {row[0]:6.2f} {row[1]:10.2f} {row[2]:6.2f} {row[3]:10.2f}")
    print(f"{'protocol':34s} {'s':>6s} {'no slowing':>10s} {'ratio':>6s}")
    for label, proto in (("the default protocol", Protocol.load(None)), ("the short therapy", SHORT),
                         ("the short therapy, fast", FAST)):
        on = plan_protocol(PatientModel(*TRUE), proto, RigLimits())
        off = plan_protocol(PatientModel(*TRUE), proto, RigLimits(), end_range=None)
        print(f"{label:34s} {on.duration:6.1f} {off.duration:10.1f} {on.duration / off.duration:6.3f}")


def _contact(seen: list[dict], box, why: str, axes, side) -> tuple[float, float, float]:
    """From the plant's truth: the furthest past the ROM (deg), the peak joint moment and the limit's
    equivalent at that pose for the gimbal backed off (N m; nan if none was)."""
    ex = np.array([_excess(t, box) for t in seen])
    k = int(np.argmax(ex))
    moment = max(max(abs(t["m_alpha"]), abs(t["m_beta"])) for t in seen)
    eq = math.nan
    if why.startswith("back-off"):
        joint = 0 if abs(seen[k]["m_alpha"]) >= abs(seen[k]["m_beta"]) else 1
        eq = _limit_moment(axes, side, seen[k]["psi"], seen[k]["theta"], joint, 0 if "psi" in why else 1)
    return float(ex.max()), float(moment), eq


def late_host(seeds: int) -> None:
    """The twin's contacts with half the host's setpoints late (SimRig.late_setpoints: 5 ms mean, at most
    30 ms, in order): the harsher stream than the emulator's host, seed by seed."""
    print(f"\nThe current limit alone on the twin, the host late (half the setpoints, 5 ms mean), {seeds} seeds a case:")
    print(f"{'case':34s} {'peak/eq':>12s} {'over 1':>7s} {'past ROM deg':>12s}")
    for name, axes, side, model, foot, start in CASES:
        if start == (-8.0, 0.0):
            continue                                   # moves away from the ROM: no contact
        plan = plan_protocol(model, SHORT, RigLimits())
        ratios, worst = [], 0.0
        for seed in range(1, seeds + 1):
            rig = SimRig(sim_axes=axes, side=side, realtime=False, foot_rom=foot, start_deg=start)
            rig.late_setpoints(0.005, seed)
            seen: list[dict] = []
            rig.at(0.0, lambda r: (seen.append(r.truth()), r.after(0.002, lambda q: _look(q, seen))))
            why = "completed"
            try:
                run_plan(rig, plan, RigLimits(), None, echo=None, zero=True)
            except RunAborted as exc:
                why = "back-off " + ("psi" if "psi gimbal" in str(exc) else "theta") if "backed off" in str(exc) else "other"
            excess, moment, eq = _contact(seen, rig.plant._box, why, axes, side)
            ratios.append(moment / eq)
            worst = max(worst, excess)
        print(f"{name:34s} {min(ratios):5.2f}-{max(ratios):5.2f} {sum(r > 1 for r in ratios):3d}/{seeds:<3d} {worst:12.2f}")


def _look(rig, seen):
    seen.append(rig.truth())
    rig.after(0.002, lambda q: _look(q, seen))


def free_motion(therapies: int, emulator: bool) -> None:
    proto = Protocol.load(None)
    model = PatientModel(*TRUE)
    plan = plan_protocol(model, proto, RigLimits())
    print(f"\nFree motion: the default protocol ({plan.duration:.0f} s), every check on, foot ROM {FOOT.text()}:")
    print(f"{'rig':34s} {'runs':>5s} {'completed':>9s} {'back-offs':>9s} {'sense faults':>12s} {'peak current A':>14s}")
    peak, done, trips, sense = [], 0, 0, 0
    for seed in range(1, therapies + 1):
        rig = SimRig(realtime=False, seed=seed, backlash_deg=0.3, foot_rom=FOOT)
        try:
            run_plan(rig, plan, RigLimits(), None, echo=None, envelope=ModelEnvelope(model, FOOT),
                     consistency=ModelConsistency(model))
            done += 1
        except RunAborted:
            pass
        trips += rig.firmware.overloads
        sense += int(bool(rig.firmware.fault & 0x3000))
        peak.append(max(rig.firmware.peak_ma) / 1000.0)
    print(f"{'twin (unit spread, backlash 0.3 deg)':34s} {therapies:5d} {done:9d} {trips:9d} {sense:12d} {max(peak):14.3f}")
    if emulator:
        rig = EmulatorRig(sim_axes=TRUE, foot_rom=FOOT)
        cur, why = [], ""
        try:
            rep = run_plan(rig, plan, RigLimits(), None, echo=None, envelope=ModelEnvelope(model, FOOT),
                           consistency=ModelConsistency(model), on_sample=lambda k, tm: cur.append(max(tm.current_a)))
            ok = int(rep.completed)
        except RunAborted as exc:
            ok, why = 0, str(exc)
        trips = int("backed off" in why)
        print(f"{'emulator (real firmware)':34s} {1:5d} {ok:9d} {trips:9d} {int('sense_' in why):12d} {max(cur):14.3f}")
        if why:
            print(f"  the emulator's run stopped: {why}")


def wrong_foot(emulator: bool) -> None:
    model = PatientModel(*LEFT, side="left", ttj_ci95_deg=0.3, stj_ci95_deg=1.5)
    proto = Protocol.load(None)
    plan = plan_protocol(model, proto, RigLimits())
    env = ModelEnvelope(model, proto.rom)
    print("\nThe issue's wrong foot (a left foot's model and plan on its mirror image, every check on):")
    print(f"{'rig':10s} {'stopped by':44s} {'stop at s':>9s} {'past ROM, model axes':>20s} {'past ROM, true':>14s}")
    for kind in (("twin", "emulator") if emulator else ("twin",)):
        if kind == "twin":
            rig = SimRig(sim_axes=LEFT, side="right", realtime=False, foot_rom=proto.rom)
            seen: list[dict] = []
            rig.at(0.0, lambda r: _look(r, seen))
        else:
            rig = EmulatorRig(sim_axes=rig_axes(LEFT, "right"), side="right", foot_rom=proto.rom)
            rig.connect()
        box = SimRig(sim_axes=LEFT, side="right", realtime=False, foot_rom=proto.rom).plant._box
        poll = _Poll(rig) if kind == "emulator" else None
        if poll is not None:
            poll.__enter__()
        try:
            try:
                rep = run_plan(rig, plan, RigLimits(), None, echo=None, envelope=env,
                               consistency=ModelConsistency(model, "model.json"))
                why = "completed"
            except RunAborted as exc:
                rep, why = exc.report, str(exc).split(": ", 1)[1][:44]
        finally:
            if poll is not None:
                poll.__exit__()
                seen = poll.seen
        true_ex = max(_excess(t, box) for t in seen)
        at = rep.stop_reason.split("(at t = ")[1].split(" s")[0] if rep.stop_reason and "(at t = " in rep.stop_reason \
            else "nan"
        print(f"{kind:10s} {why:44s} {float(at):9.2f} {rep.envelope_peak.get('past_deg', math.nan):20.2f} "
              f"{true_ex:14.2f}")


def rom_accuracy(patients: int, emulator: bool) -> None:
    rng = np.random.default_rng(28)
    print(f"\nThe rom assessment against the twin's true ROM, {patients} patients (axes from the anatomy prior, "
          "ROM uniform DF 10-25, PF 20-40, INV 15-35, EV 8-20 deg; the model = the true axes + 0.5 deg noise, "
          "95% cones 1.7 deg):")
    errs = {k: [] for k in ("df", "pf", "inv", "ev")}
    for _ in range(patients):
        axes = tuple(rng.normal(AXIS_PRIOR_MEAN_DEG, AXIS_PRIOR_SD_DEG))
        side = str(rng.choice(["right", "left"]))
        foot = Rom(*(float(rng.uniform(lo, hi)) for lo, hi in ((10, 25), (20, 40), (15, 35), (8, 20))))
        model = PatientModel(*(a + rng.normal(0, 0.5) for a in axes), side=side, ttj_ci95_deg=1.7, stj_ci95_deg=1.7)
        rig = SimRig(sim_axes=axes, side=side, realtime=False, foot_rom=foot)
        rig.connect()
        with rig.homing():
            rig.zero()
        try:
            res = assess_rom(rig, model, cap=Rom(35, 45, 40, 30), echo=None)
        except RunAborted as exc:
            print(f"  axes {np.round(axes, 1)}: {exc}")
            continue
        for d in res.directions:
            k = d.name.lower()
            errs[k].append(d.onset_deg - getattr(foot, k) if d.onset_deg is not None else math.nan)
    print(f"{'direction':10s} {'n found':>7s} {'mean error deg':>14s} {'sd':>6s} {'worst':>7s}")
    for k, e in errs.items():
        e = np.array(e, float)
        f = e[np.isfinite(e)]
        print(f"{k.upper():10s} {len(f):4d}/{len(e):<2d} {np.mean(f):14.2f} {np.std(f):6.2f} {f[np.argmax(np.abs(f))]:7.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=12)
    ap.add_argument("--therapies", type=int, default=5)
    ap.add_argument("--late-seeds", type=int, default=10, help="seeds a case of the twin with the host late")
    ap.add_argument("--no-emulator", action="store_true")
    ap.add_argument("--end-range-only", action="store_true", help="only the end-range speed against its peer")
    args = ap.parse_args(argv)
    emu = not args.no_emulator
    end_range_peer()
    if args.end_range_only:
        return 0
    limit_alone(emu)
    late_host(args.late_seeds)
    wrong_foot(emu)
    free_motion(args.therapies, emu)
    rom_accuracy(args.patients, emu)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
