"""``ankle-ocp plan MODEL.json --protocol PROTOCOL.toml [--rig RIG.toml] --out PLAN.csv [--plot FILE.png] [--force]``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from ankle_ocp.app.session_folder import default_output, folder_protocol, standard_input
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.plan import summary_path, write_plan, write_summary
from ankle_ocp.formats.rom_assessment import accepted_rom, read_assessment
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel, check_physical
from trajectories.planner import plan_protocol
from trajectories.plot import plot_plan
from trajectories.protocol import DEFAULT_PROTOCOL, Protocol


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "plan", help="plan jerk-limited, time-optimal therapy motions about the patient's axes",
        description="Plan a therapy protocol for a patient model: time-optimal jerk-limited gimbal motions "
                    "about the identified TTJ/STJ axes, sampled at the rig's control rate. Writes PLAN.csv and "
                    "PLAN.summary.json beside it.")
    p.add_argument("model", metavar="MODEL.json", help="patient model written by identify, or a session folder")
    p.add_argument("--protocol", metavar="PROTOCOL.toml", default=None,
                   help="therapy protocol (default: the built-in 3-exercise protocol)")
    p.add_argument("--rig", metavar="RIG.toml", default=None, help="gimbal limits (default: built-in limits)")
    p.add_argument("--rom-from", metavar="ROM.json", default=None,
                   help="the patient's passive ROM measured by 'ankle-ocp rom' and accepted by a clinician: it "
                        "replaces the protocol's rom_deg (where measured)")
    p.add_argument("--out", metavar="PLAN.csv", help="plan CSV to write (default with a session folder: its plan.csv)")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="also plot the plan (PNG)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--quiet", action="store_true", help="do not print the summary table")
    p.set_defaults(func=run_plan)


def run_plan(args: argparse.Namespace) -> int:
    given = Path(args.model)
    args.model = str(standard_input(given, "model"))
    args.protocol = folder_protocol(given, args.protocol)
    args.out = default_output(args.out, [given])
    out = Path(args.out)
    folder = None
    if out.is_dir() or str(args.out).endswith(("/", "\\")):  # a session folder: standard names inside
        folder = out
        folder.mkdir(parents=True, exist_ok=True)
        out = folder / "plan.csv"
    outputs = [out, summary_path(out)] + ([Path(args.plot)] if args.plot else [])
    if not args.force:
        for o in outputs:
            if o.exists():
                raise BadInput("exists; pass --force to overwrite", file=str(o))
    if out.suffix.lower() != ".csv":
        raise BadInput("the plan must be a .csv file", file=str(out), where="--out")
    if args.plot and Path(args.plot).suffix.lower() != ".png":
        raise BadInput("the plot must be a .png file", file=args.plot, where="--plot")
    model = check_physical(PatientModel.load(args.model), str(args.model))
    for note in model.notes:
        print(f"ankle-ocp plan: note: {args.model}: {note}", file=sys.stderr)
    protocol = Protocol.load(args.protocol)
    if args.rom_from is not None:
        protocol = protocol.with_rom(accepted_rom(read_assessment(args.rom_from), protocol.rom, args.rom_from),
                                     args.rom_from)
    limits = RigLimits.load(args.rig)
    plan = plan_protocol(model, protocol, limits)
    plan.summary["model"] = str(args.model)
    plan.summary["rig"] = str(args.rig) if args.rig else "built-in defaults"
    if args.rom_from is not None:
        plan.summary["rom_from"] = str(args.rom_from)
    write_plan(plan, out)
    write_summary(plan, summary_path(out))
    if folder is not None:  # keep the protocol beside the plan, as the report expects

        proto_copy = folder / "protocol.toml"
        src = Path(args.protocol) if args.protocol else DEFAULT_PROTOCOL
        if not proto_copy.exists() or (args.force and proto_copy.resolve() != src.resolve()):
            proto_copy.write_text(src.read_text())
    if args.plot:
        plot_plan(plan, args.plot, model=model, rom=protocol.rom)
    if not args.quiet:
        print_summary(plan.summary, out)
    for w in plan.summary.get("warnings", []):
        print(f"ankle-ocp plan: warning: {w}", file=sys.stderr)
    return 0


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
