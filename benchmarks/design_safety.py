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
whole path (sweep and stop-and-go route, every 50 ms). Run: ``python benchmarks/design_safety.py``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
import sys

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ankle_ocp.encoders import EncoderModel  # noqa: E402
from ankle_ocp.limits import RigLimits  # noqa: E402
from ankle_ocp.rom import Rom  # noqa: E402
from identification.design import design  # noqa: E402
from identification.fisher import DEFAULT_PRIOR  # noqa: E402
from identification.path_safety import (PopulationSafety, joint_excess_deg, population_path_check,  # noqa: E402
                                        sample_patients)


def row(name: str, rom: Rom, limits: RigLimits, budget_s: float, safety, patients) -> dict:
    t0 = time.perf_counter()
    d = design(rom, limits, budget_s, encoders=EncoderModel.paper(rest="edge-outward"), safety=safety)
    wall = time.perf_counter() - t0
    at_poses = joint_excess_deg(patients, d.poses_deg, rom)
    c = population_path_check(d.poses_deg, limits, rom, patients)
    return {"name": name, "rom": f"{rom.df:g}/{rom.pf:g}/{rom.inv:g}/{rom.ev:g}", "n": len(d.poses_deg),
            "ttj": d.expected_sd_deg["ttj"], "stj": d.expected_sd_deg["stj"],
            "poses_out": 100 * float((at_poses > 1e-6).mean()), "path": c, "design_s": wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=2026, help="seed of the checking population (not the designs')")
    ap.add_argument("--budget-s", type=float, default=15.0)
    args = ap.parse_args()
    limits = RigLimits()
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


if __name__ == "__main__":
    main()
