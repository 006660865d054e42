"""Is the first design stage safe for the population? The old rule against the new one, same run.

The first, population-safe stage of ``ankle-ocp design`` (15 s, edge-outward rest model, ROM on
every prior point) designed two ways:

* ``old`` — the ROM imposed at the poses and along the path for the prior's mean and its eight
  ±2σ cubature points only (``design()`` without a safety rule);
* ``new`` — with :class:`identification.path_safety.PopulationSafety` (the CLI's rule): the ROM
  and reach imposed on 3,000 sampled patients, accepted when 3,000 others show ≥ 99.9 % safe with
  a 95 % Clopper-Pearson bound.

Each pattern is then checked on ``--patients`` (default 10,000) patients drawn from the prior with
a seed neither design used, at the poses only (what ``design`` printed before) and along the
whole path (the sweep, and the stop-and-go route ``acquire`` drives, ``outward_route``) at every control
period (10 ms: every setpoint the rig is sent; the design's own check samples it every 50 ms).

The second stage (``design --model --session``, 45 s from neutral, default ROM) after the new
first stage acquired on the twin (hidden axes 14, 75, 38, 26, ``SimRig`` seed 0) and identified:
``old`` — the ROM and reach for the estimate's prior points only (``safe=False``); ``new`` — the
population rule over the patients the estimate allows
(:func:`identification.sequential.estimate_safety`: its prior times the anatomy prior). Both are
checked on fresh patients of that population and of the estimate's prior alone.
The later stages of a staged session (``identification.stages``, ``--staged``): after the first
stage acquired on the same twin, each next stage ``next_stage`` proposes for the rest of a 60 s
budget (15 s stop-and-go while a cone is wide, then a continuous sweep in whole passes or
stop-and-go), acquired and identified with the sessions before it, until a continuous one; each
checked at every control period on fresh patients of the population its estimate allows, a
sweep's reverse legs included.
Run: ``python benchmarks/design_safety.py [--staged]``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
import sys

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ankle_ocp.encoders import EncoderModel  # noqa: E402
from ankle_ocp.errors import SolverFailure  # noqa: E402
from ankle_ocp.limits import RigLimits  # noqa: E402
from ankle_ocp.rom import Rom  # noqa: E402
from identification.design import design  # noqa: E402
from identification.fisher import DEFAULT_PRIOR  # noqa: E402
from identification.path_safety import (PopulationSafety, joint_excess_deg, population_path_check,  # noqa: E402
                                        sample_patients)
from identification.fit import identify  # noqa: E402
from identification.sequential import estimate_population, prior_from_identification, redesign_for_prior  # noqa: E402
from hil.acquire import acquire  # noqa: E402
from hil.sim_rig import SimRig  # noqa: E402

#: the twin of the second-stage rows (the default ``ankle-ocp session`` of docs/safety.md H25)
HIDDEN = (14.0, 75.0, 38.0, 26.0)


def row(name: str, rom: Rom, limits: RigLimits, budget_s: float, safety, patients) -> dict:
    t0 = time.perf_counter()
    d = design(rom, limits, budget_s, encoders=EncoderModel.paper(rest="edge-outward"), safety=safety)
    return figures(name, rom, limits, d, time.perf_counter() - t0, patients)


def figures(name: str, rom: Rom, limits: RigLimits, d, wall: float, patients) -> dict:
    at_poses = joint_excess_deg(patients, d.poses_deg, rom)
    c = population_path_check(d.poses_deg, limits, rom, patients, every=1)   # every setpoint the rig is sent
    return {"name": name, "rom": f"{rom.df:g}/{rom.pf:g}/{rom.inv:g}/{rom.ev:g}", "n": len(d.poses_deg),
            "ttj": d.expected_sd_deg["ttj"], "stj": d.expected_sd_deg["stj"],
            "poses_out": 100 * float((at_poses > 1e-6).mean()), "path": c, "design_s": wall, "design": d}


def second_stage(first, limits: RigLimits, budget_s: float, n: int, seed: int) -> list[tuple[str, dict]]:
    """The second stage after ``first`` acquired on the twin, without and with the population rule, each
    checked on fresh patients the estimate allows and on fresh patients of the estimate's prior alone."""
    enc = EncoderModel.paper(rest="edge-outward")
    s1 = acquire(SimRig(sim_axes=HIDDEN, realtime=False, seed=0), first.poses_deg, None, echo=None)
    prior = prior_from_identification(identify(s1, EncoderModel.for_session(s1.comments)))
    done = np.column_stack([s1.psi_deg, s1.theta_deg])
    pops = {"estimate x anatomy": sample_patients(estimate_population(prior), n, [seed, 98]),
            "estimate's prior alone": sample_patients(prior, n, [seed, 97])}
    out = []
    for name, safe in (("old", False), ("new", True)):
        t0 = time.perf_counter()
        try:
            d = redesign_for_prior(prior, done, budget_s, Rom(), limits, enc, start_deg=(0.0, 0.0), safe=safe)
        except SolverFailure as exc:                 # refused: a row that says so
            out += [(who, {"name": name, "refused": str(exc), "design_s": time.perf_counter() - t0}) for who in pops]
            print(f"  second stage {name}: refused ({exc})", file=sys.stderr, flush=True)
            continue
        wall = time.perf_counter() - t0
        out += [(who, figures(name, Rom(), limits, d, wall, P)) for who, P in pops.items()]
        print(f"  second stage {name}: {wall:.1f} s", file=sys.stderr, flush=True)
    return out


def later_stages(first, limits: RigLimits, n: int, seed: int) -> list[dict]:
    """Stages 2, 3, 4 (``next_stage`` each time, for the rest of 60 s, until a continuous one) of a
    staged session on the twin, each checked on ``n`` fresh patients of its own population."""
    from ankle_ocp.formats.session import combine_sessions
    from identification.stages import StageKind, next_stage

    enc = EncoderModel.paper(rest="edge-outward")
    rig = SimRig(sim_axes=HIDDEN, realtime=False, seed=0)
    sessions = [acquire(rig, first.poses_deg, None, echo=None)]
    out, spent = [], 15.0
    for k in (2, 3, 4):
        both = combine_sessions(sessions) if len(sessions) > 1 else sessions[0]
        ident = identify(both, EncoderModel.for_session(both.comments))
        prior = prior_from_identification(ident)
        done = np.vstack([np.column_stack([x.psi_deg, x.theta_deg]) for x in sessions])
        t0 = time.perf_counter()
        nxt = next_stage(prior, ident.ci95_deg, done, 60.0 - spent, k, Rom(), limits, enc)
        wall = time.perf_counter() - t0
        if not nxt.proceed:
            out.append({"name": f"stage {k}", "refused": f"stopped: {nxt.stop.value}", "design_s": wall})
            break
        P = sample_patients(estimate_population(prior), n, [seed, 90 + k])
        c = population_path_check(nxt.poses_deg, limits, Rom(), P, every=1)
        out.append({"name": f"stage {k} ({nxt.kind.value}, {nxt.budget_s:g} s)", "n": len(nxt.poses_deg),
                    "ttj": nxt.predicted_sd_deg["ttj"], "stj": nxt.predicted_sd_deg["stj"],
                    "poses_out": 100 * float((joint_excess_deg(P, nxt.poses_deg, Rom()) > 1e-6).mean()),
                    "path": c, "design_s": wall, "cones": dict(ident.ci95_deg)})
        print(f"  {out[-1]['name']}: {wall:.1f} s", file=sys.stderr, flush=True)
        if nxt.kind is StageKind.CONTINUOUS:
            break
        sessions.append(acquire(rig, nxt.poses_deg, None, zero=False, echo=None))
        spent += nxt.budget_s
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--staged", action="store_true", help="only the later stages of a staged session")
    ap.add_argument("--patients", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=2026, help="seed of the checking population (not the designs')")
    ap.add_argument("--budget-s", type=float, default=15.0)
    ap.add_argument("--second-s", type=float, default=45.0, help="the second stage's budget (default 45)")
    args = ap.parse_args()
    limits = RigLimits()
    if args.staged:
        first = design(Rom(), limits, args.budget_s, encoders=EncoderModel.paper(rest="edge-outward"),
                       safety=PopulationSafety())
        rows = later_stages(first, limits, args.patients, args.seed)
        print(f"\nlater stages of a staged session (60 s, ROM {Rom().text()}, twin {HIDDEN}), each checked at every "
              f"control period on {args.patients} fresh patients of the population its estimate allows\n")
        print("| stage | decided on cones TTJ / STJ ° | poses driven | predicted sd TTJ / STJ (deg) | beyond ROM at a pose | "
              "safe along the path | beyond | cannot follow | worst excursion (deg) | 95 % upper bound unsafe | "
              "design (s) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            if "refused" in r:
                print(f"| {r['name']} | {r['refused']} | | | | | | | | | {r['design_s']:.1f} |")
                continue
            c = r["path"]
            print(f"| {r['name']} | {r['cones']['ttj']:.3f} / {r['cones']['stj']:.3f} | {r['n']} | {r['ttj']:.3f} / "
                  f"{r['stj']:.3f} | {r['poses_out']:.2f} % | {100 * c['inside']:.2f} % | {c['beyond']} | "
                  f"{c['unreachable']} | {c['worst_deg']:.2f} | {100 * c['upper_bound']:.3f} % | {r['design_s']:.1f} |")
        return
    patients = sample_patients(DEFAULT_PRIOR, args.patients, [args.seed, 99])
    rows = []
    for rom in (Rom(), Rom(20, 40, 30, 15)):
        for name, safety in (("old", None), ("new", PopulationSafety())):
            rows.append(row(name, rom, limits, args.budget_s, safety, patients))
            print(f"  {name} {rows[-1]['rom']}: {rows[-1]['design_s']:.1f} s", file=sys.stderr, flush=True)
    print(f"\nfirst design stage ({args.budget_s:g} s), checked on {args.patients} fresh patients from the prior\n")
    print("| rule | ROM DF/PF/INV/EV | poses | prior-RMS sd TTJ / STJ (deg) | beyond ROM at a pose | "
          "safe along the path | beyond | cannot follow | worst excursion (deg) | 95 % upper bound unsafe | "
          "design (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        c = r["path"]
        print(f"| {r['name']} | {r['rom']} | {r['n']} | {r['ttj']:.3f} / {r['stj']:.3f} | {r['poses_out']:.2f} % | "
              f"{100 * c['inside']:.2f} % | {c['beyond']} | {c['unreachable']} | {c['worst_deg']:.2f} | "
              f"{100 * c['upper_bound']:.3f} % | {r['design_s']:.1f} |")
    print("\nnew / old (same ROM): unsafe fraction along the path, and the price in predicted sd")
    for old, new in zip(rows[::2], rows[1::2]):
        uo, un = 1 - old["path"]["inside"], 1 - new["path"]["inside"]
        print(f"  ROM {old['rom']}: unsafe {100 * uo:.2f} % -> {100 * un:.3f} % "
              f"({uo / max(un, 1.0 / args.patients):.0f}x fewer), sd TTJ x{new['ttj'] / old['ttj']:.2f}, "
              f"STJ x{new['stj'] / old['stj']:.2f}")
    second = second_stage(rows[1]["design"], limits, args.second_s, args.patients, args.seed)
    print(f"\nsecond design stage ({args.second_s:g} s, ROM {Rom().text()}, twin {HIDDEN}), checked on "
          f"{args.patients} fresh patients of each population\n")
    print("| rule | checked on | poses | prior-RMS sd TTJ / STJ (deg) | beyond ROM at a pose | safe along the path | "
          "beyond | cannot follow | worst excursion (deg) | 95 % upper bound unsafe | design (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for who, r in second:
        if "refused" in r:
            print(f"| {r['name']} | {who} | refused: {r['refused']} | | | | | | | | {r['design_s']:.1f} |")
            continue
        c = r["path"]
        print(f"| {r['name']} | {who} | {r['n']} | {r['ttj']:.3f} / {r['stj']:.3f} | {r['poses_out']:.2f} % | "
              f"{100 * c['inside']:.2f} % | {c['beyond']} | {c['unreachable']} | {c['worst_deg']:.2f} | "
              f"{100 * c['upper_bound']:.3f} % | {r['design_s']:.1f} |")
    old2, new2 = second[0][1], second[2][1]
    if "refused" in old2 or "refused" in new2:
        return
    print(f"\nsecond stage new / old: design time x{new2['design_s'] / old2['design_s']:.2f}, "
          f"sd TTJ x{new2['ttj'] / old2['ttj']:.2f}, STJ x{new2['stj'] / old2['stj']:.2f}")


if __name__ == "__main__":
    main()
