"""``ankle-ocp demo`` (the whole workflow on a synthetic patient) and ``ankle-ocp report FOLDER``."""
from __future__ import annotations

import argparse
import math
from ankle_ocp.app.cliutil import add_patient_option, patient_ref, said_recorded
from ankle_ocp.app.pipeline import ReportRequest, report
from ankle_ocp.app.workflow import run_demo as demo
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.pattern import parse_pattern


def register(sub: argparse._SubParsersAction) -> None:
    register_demo(sub)
    register_report(sub)


def register_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="the whole workflow on a synthetic patient: acquire, identify, plan, run, report",
        description="A synthetic patient with non-textbook axes on the simulated rig (default) or the emulated "
                    "firmware: the designed acquisition and identification ('ankle-ocp session', each "
                    "acquisition inside its joint-space envelope), the default protocol planned about the "
                    "identified axes, execution with tracking, and an HTML report, all in one session folder. "
                    "No hardware.")
    p.add_argument("--out", default="demo-output", metavar="DIR", help="session folder to write (default ./demo-output)")
    p.add_argument("--rig", choices=("sim", "emulator"), default="sim",
                   help="sim: in-process digital twin (default); emulator: the real firmware under simavr")
    p.add_argument("--realtime", action="store_true",
                   help="sim only: pace the simulation to the wall clock (the emulator always runs in real time)")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--short", dest="short", action="store_true", default=None,
                        help="shortened protocol: one repetition of each exercise (default when running in real time)")
    length.add_argument("--full", dest="short", action="store_false",
                        help="the full default protocol (default on the simulated clock; 3.5 min in real time)")
    p.add_argument("--force", action="store_true", help="replace the session files of a non-empty DIR")
    p.add_argument("--pattern", default=None, metavar="paper|grid:AMP:N|PATTERN.csv",
                   help="acquire this one pattern without a joint-space envelope (the twin's synthetic patient "
                        "allows it) instead of the designed session (default)")
    p.add_argument("--continuous", action="store_true",
                   help="acquire continuously: sweep the pattern for --duration-s and record every telemetry row")
    p.add_argument("--duration-s", type=float, default=None, metavar="T",
                   help="with --continuous: sweep for T seconds (default 40) through --pattern (default paper)")
    p.set_defaults(func=run_demo)


def register_report(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser(
        "report", help="self-contained HTML report of a session folder",
        description="Make one HTML file (pictures embedded, no external resources; opens offline) from a session "
                    "folder: identified axes with confidence cones in three anatomical views, clinical angles against "
                    "normal ranges, fit quality, the plan and the run. Missing stages are shown as 'not run yet'.")
    r.add_argument("folder", metavar="SESSION_FOLDER", help="folder with session.csv, model.json, protocol.toml, plan.csv, run_log.csv")
    r.add_argument("--out", metavar="FILE.html", default=None, help="report to write (default SESSION_FOLDER/report.html)")
    r.add_argument("--force", action="store_true", help="overwrite an existing report")
    add_patient_option(r, "the report (kept in the record's store, a report made again as its next version)")
    r.set_defaults(func=run_report)


def run_demo(args: argparse.Namespace) -> int:
    if args.realtime and args.rig != "sim":
        raise BadInput("--realtime applies to --rig sim (the emulator always runs in real time)", where="--realtime")
    if args.duration_s is not None and not args.continuous:
        raise BadInput("--duration-s applies to --continuous (stop-and-go takes as long as its pattern)",
                       where="--duration-s")
    continuous_s = None
    if args.continuous:
        continuous_s = 40.0 if args.duration_s is None else args.duration_s
        if not (math.isfinite(continuous_s) and continuous_s > 0):
            raise BadInput(f"expected a positive duration in seconds, got {continuous_s:g}", where="--duration-s")
    if args.pattern is not None:
        parse_pattern(args.pattern)                     # bad input before the folder is touched
    demo(args.out, rig=args.rig, force=args.force, realtime=args.realtime, short=args.short,
         continuous_s=continuous_s, pattern=args.pattern)
    return 0


def run_report(args: argparse.Namespace) -> int:
    res = report(ReportRequest(args.folder, args.out, args.force, patient=patient_ref(args)))
    print(f"wrote {res.path}")
    return said_recorded("report", res.recorded)
