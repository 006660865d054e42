"""``ankle-ocp plan MODEL.json --protocol PROTOCOL.toml [--rig-config RIG.toml] [--rom-from ROM.json]
--out PLAN.csv [--plot FILE.png] [--force]``:
the options as a :class:`~ankle_ocp.app.pipeline.PlanRequest`, its result as the summary table."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from ankle_ocp.app.cliutil import add_patient_option, old_rig_spelling, patient_ref, refuse_old_rig_spelling, said_recorded
from ankle_ocp.app.pipeline import Controls, PlanRequest, plan


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "plan", help="plan jerk-limited, time-optimal therapy motions about the patient's axes",
        description="Plan a therapy protocol for a patient model: time-optimal jerk-limited gimbal motions "
                    "about the identified TTJ/STJ axes, sampled at the rig's control rate. Writes PLAN.csv and "
                    "PLAN.summary.json beside it.")
    p.add_argument("model", metavar="MODEL.json", help="patient model written by identify, or a session folder")
    p.add_argument("--protocol", metavar="PROTOCOL.toml", default=None,
                   help="therapy protocol (default: the built-in 3-exercise protocol)")
    p.add_argument("--rig-config", metavar="RIG.toml", default=None,
                   help="gimbal limits (default: built-in limits, docs/formats.md#rig-toml)")
    old_rig_spelling(p)
    p.add_argument("--rom-from", metavar="ROM.json", default=None,
                   help="the patient's passive ROM measured by 'ankle-ocp rom' and accepted by a clinician: it "
                        "replaces the protocol's rom_deg (where measured)")
    p.add_argument("--out", metavar="PLAN.csv", help="plan CSV to write (default with a session folder: its plan.csv)")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="also plot the plan (PNG)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--quiet", action="store_true", help="do not print the summary table")
    add_patient_option(p, "the plan (planned inside the patient's current ROM in the record, not the protocol's)")
    p.set_defaults(func=run_plan)


def run_plan(args: argparse.Namespace) -> int:
    refuse_old_rig_spelling(args, "plan")
    res = plan(PlanRequest(args.model, args.out, args.protocol, args.rig_config, args.plot, rom_from=args.rom_from,
                           force=args.force,
                           controls=Controls(warn=lambda w: print(f"ankle-ocp plan: {w}", file=sys.stderr),
                                             echo=None if args.quiet else print),
                           patient=patient_ref(args)))
    if not args.quiet:
        print_summary(res.plan.summary, res.path)
    return said_recorded("plan", res.recorded)


def print_summary(s: dict, out: Path) -> None:
    rows = []
    for e in s["exercises"]:
        pk = e["peak_fraction"]
        rows.append([e["label"], e["mode"], str(e["reps"]), f"{e['duration_s']:.2f}", f"{e['toppra_bound_s']:.2f}",
                     f"{e['ratio_to_toppra']:.3f}" if e["ratio_to_toppra"] else "-",
                     "/".join(f"{x:.0%}" for x in pk["velocity"]), "/".join(f"{x:.0%}" for x in pk["acceleration"]),
                     "/".join(f"{x:.0%}" for x in pk["jerk"]), f"{pk['joint_speed']:.0%}"])
    pk = s["peak_fraction"]
    rows.append(["total", "", "", f"{s['duration_s']:.2f}", f"{s['toppra_bound_s']:.2f}", f"{s['ratio_to_toppra']:.3f}",
                 "/".join(f"{x:.0%}" for x in pk["velocity"]), "/".join(f"{x:.0%}" for x in pk["acceleration"]),
                 "/".join(f"{x:.0%}" for x in pk["jerk"]), ""])
    head = ["exercise", "mode", "reps", "duration s", "toppra bound s", "ratio", "peak vel ψ/θ", "peak acc ψ/θ",
            "peak jerk ψ/θ", "joint speed/cap"]
    table = Table(title=f"plan {out} ({s['n_samples']} samples at {s['control_rate_hz']:g} Hz, planned in {s['plan_time_s']:.2f} s)")
    for h in head:
        table.add_column(h, justify="left" if h in ("exercise", "mode") else "right",
                         no_wrap=h in ("exercise", "mode"))
    for r in rows:
        table.add_row(*r)
    Console(file=sys.stdout, width=140).print(table)
