"""The run-time joint-space envelope (ankle_ocp/envelope.py): what one control tick's check costs,
against the scalar closed chain the twin solves per pose (the peer) and the 10 ms control period;
and the figures of a stop (how far past the ROM the foot got, the margin used) on the sim rig.

    .venv/bin/python benchmarks/envelope.py [--repeat 300]
"""
from __future__ import annotations

import argparse
import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ankle_ocp.chain import ChainModel, solve_chain  # noqa: E402
from ankle_ocp.envelope import ModelEnvelope, PopulationEnvelope  # noqa: E402
from ankle_ocp.limits import RigLimits  # noqa: E402
from ankle_ocp.model import PatientModel  # noqa: E402
from ankle_ocp.rom import Rom  # noqa: E402
from hil.executor import RunAborted, run_plan  # noqa: E402
from hil.sim_rig import SimRig  # noqa: E402

AXES = (10.0, 79.0, 42.0, 22.0)


def per_call_us(fn, repeat: int) -> float:
    return min(timeit.repeat(fn, number=repeat, repeat=3)) / repeat * 1e6


def costs(repeat: int) -> None:
    model = PatientModel(*AXES, ttj_ci95_deg=1.0, stj_ci95_deg=1.5)
    env, pop = ModelEnvelope(model, Rom()), PopulationEnvelope(Rom())
    chain = ChainModel.from_patient(model, with_positions=False)
    rng = np.random.default_rng(0)
    P = rng.uniform(-15, 15, (745, 3))
    peer = per_call_us(lambda: solve_chain(chain, chain.create_data(), 5.0, -3.0), repeat)
    rows = [("scalar solve_chain, 1 pose (peer)", peer),
            ("model envelope, 1 measured pose (a tick)", per_call_us(lambda: env.measured([5.0], [-3.0], [2.0]), repeat)),
            ("population envelope, 1 measured pose", per_call_us(lambda: pop.measured([5.0], [-3.0], [2.0]), repeat)),
            ("model envelope, 100 setpoints (a 1 s move)",
             per_call_us(lambda: env.setpoints(P[:100, 0], P[:100, 1]), max(1, repeat // 10))),
            ("population envelope, 100 setpoints",
             per_call_us(lambda: pop.setpoints(P[:100, 0], P[:100, 1]), max(1, repeat // 10))),
            ("model envelope, 745 setpoints (a whole plan)",
             per_call_us(lambda: env.setpoints(P[:, 0], P[:, 1]), max(1, repeat // 30)))]
    print("| check | µs per call | / peer | % of a 10 ms tick |\n|---|---|---|---|")
    for name, us in rows:
        print(f"| {name} | {us:.0f} | {us / peer:.2f} | {us / 100:.1f} |")


def figures() -> None:
    from trajectories.planner import plan_protocol
    from trajectories.protocol import Protocol
    from ankle_ocp.formats.plan import Plan
    from ankle_ocp.formats.pattern import parse_pattern
    from ankle_ocp.moves import rest_to_rest_path

    rom = Rom(df=14.0, pf=12.0, inv=10.0, ev=10.0)
    proto = Protocol.from_dict({"rest_s": 0.3, "rom_deg": {"df": rom.df, "pf": rom.pf, "inv": rom.inv, "ev": rom.ev},
                                "exercise": [{"kind": "dfpf", "df_deg": 8, "pf_deg": 10, "reps": 1,
                                              "max_speed_dps": 20}]})
    model, limits = PatientModel(*AXES), RigLimits()
    plan = plan_protocol(model, proto, limits)
    print("\n| case | stop | foot's largest excess over the ROM (measured) | margin |\n|---|---|---|---|")
    for scale in (1.25, 1.3, 1.5, 2.0):
        t = np.arange(0.0, plan.t[-1] * scale + 1e-9, plan.dt)
        g = np.column_stack([np.interp(t / scale, plan.t, plan.gimbal[:, i]) * scale for i in range(3)])
        edited = Plan(t, g, np.zeros((len(t), 2)), ["plan"] * len(t), plan.dt)
        try:
            rep = run_plan(SimRig(sim_axes=AXES, realtime=False), edited, limits, None,
                           envelope=ModelEnvelope(model, rom), echo=None)
            stop = "none"
        except RunAborted as exc:
            rep, stop = exc.report, exc.report.stop_reason.split(":")[1].split(" at")[0].strip()
        pk = rep.envelope_peak
        print(f"| plan x{scale:g} (slowed x{scale:g}) | {stop} | {pk['what']} {pk['past_deg']:+.2f} deg | "
              f"{pk['margin_deg']:.2f} deg |")
    print("\n| pattern | ROM | worst plausible patient at a pose | past the ROM | acquire (its path) |\n|---|---|---|---|---|")
    for name in ("paper", "grid:5:3", "grid:8:3", "grid:10:5"):
        for r in (Rom(), Rom(20, 40, 30, 15), Rom(15, 30, 20, 10)):
            _, path, _, _ = rest_to_rest_path(np.vstack([parse_pattern(name), [(0.0, 0.0)]]), limits)
            env = PopulationEnvelope(r)
            w = max((env.setpoints([p], [t]) for p, t in parse_pattern(name)[:, :2]), key=lambda e: e.past_deg)
            refused = env.setpoints(path[:, 0], path[:, 1]).breached
            print(f"| {name} | {r.text()} | {w.detail.replace('the plausible patient ', '')} {w.what} "
                  f"{w.value_deg:.2f} deg | {w.past_deg:+.2f} deg | {'refused' if refused else 'driven'} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=300)
    args = ap.parse_args()
    costs(args.repeat)
    figures()


if __name__ == "__main__":
    main()
