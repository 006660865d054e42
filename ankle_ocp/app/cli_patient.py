"""``ankle-ocp patient add|list|show|rom``: the patients of the record, their visits, ROM and axes over time."""
from __future__ import annotations

import argparse

from ankle_ocp.app.cliutil import add_db_option, date_arg, rom_arg
from ankle_ocp.model import SIDES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("patient", help="the patient record: add a patient, list them, show one, enter a measured ROM",
                       description="Patients of the record (SQLite in the state folder by default, or --db URL): a "
                                   "pseudonymous id (never a name), the foot, the ROM measured at intake and at visits; "
                                   "'show' gives the visits with the ROM, the axes and their cones, the dose and the "
                                   "tracking of each.")
    ps = p.add_subparsers(dest="patient_command", metavar="add|list|show|rom", parser_class=type(p),
                          help="what to do with the patients")
    ps.required = True
    a = ps.add_parser("add", help="add a patient", description="Add a patient under a pseudonymous id.")
    a.add_argument("pid", metavar="ID", help="pseudonymous id: 2-32 letters, digits, '-' or '_', with a digit (e.g. P0042)")
    a.add_argument("--side", choices=SIDES, required=True, help="the foot that is treated")
    a.add_argument("--rom", type=rom_arg, default=None, metavar="DF,PF,INV,EV",
                   help="the ROM measured at intake, degrees (the record's ROM guards every plan and run)")
    a.add_argument("--notes", default="", help="clinical notes, without names or other identifying details")
    a.add_argument("--date", type=date_arg, default=None, metavar="YYYY-MM-DD",
                   help="when the intake ROM was measured (default: now)")
    a.set_defaults(func=add_cmd)
    ls = ps.add_parser("list", help="list the patients", description="The patients of the record, with their visits.")
    ls.add_argument("--contains", default=None, metavar="TEXT", help="only ids containing TEXT")
    ls.set_defaults(func=list_cmd)
    sh = ps.add_parser("show", help="one patient's visits, ROM and axes over time",
                       description="One patient: the ROM in force, the latest accepted model, and per visit the ROM, "
                                   "the axes with their 95 % cones, the dose and the tracking; then every report kept "
                                   "in the record (each version, where it is in the store).")
    sh.add_argument("pid", metavar="ID", help="the patient's pseudonymous id")
    sh.set_defaults(func=show_cmd)
    r = ps.add_parser("rom", help="enter the ROM measured on the patient today (or at a visit)",
                      description="Enter a measured ROM. The newest one is the patient's current ROM: run refuses "
                                  "plans wider than it, plan --patient plans inside it.")
    r.add_argument("pid", metavar="ID", help="the patient's pseudonymous id")
    r.add_argument("rom", type=rom_arg, metavar="DF,PF,INV,EV", help="the ROM measured, degrees")
    r.add_argument("--visit", type=int, default=None, metavar="N", help="measured at visit N (default: today)")
    r.set_defaults(func=rom_cmd)
    for q in (a, ls, sh, r):
        add_db_option(q)


def _open(args):
    from ankle_ocp.app.record import open_record  # local import: sqlalchemy is loaded only by the commands of the record
    return open_record(args.db)


def _rom_text(rom) -> str:
    return "-" if rom is None else f"DF {rom.df:g} / PF {rom.pf:g} / INV {rom.inv:g} / EV {rom.ev:g}"


def add_cmd(args: argparse.Namespace) -> int:
    with _open(args) as rec:
        p = rec.add_patient(args.pid, args.side, args.notes, args.rom, args.date)
        print(f"added patient {p.pid} ({p.side} foot), ROM {_rom_text(p.rom)} deg; record {rec.loc.shown}")
    return 0


def list_cmd(args: argparse.Namespace) -> int:
    with _open(args) as rec:
        rows = rec.patients(args.contains)
        if not rows:
            print(f"no patients in the record {rec.loc.shown}" + (f" with {args.contains!r} in the id" if args.contains else ""))
            return 0
        print(f"{'id':<16} {'foot':<6} {'visits':>6}  current ROM (deg)")
        for p in rows:
            print(f"{p.pid:<16} {p.side:<6} {p.visits:>6}  {_rom_text(p.rom)}")
    return 0


def _cone(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def show_cmd(args: argparse.Namespace) -> int:
    with _open(args) as rec:
        p = rec.patient(args.pid)
        visits = rec.visits(args.pid)
        latest = rec.latest_model(args.pid)
        store = rec.store
    print(f"patient {p.pid}, {p.side} foot; in the record since {p.created_at:%Y-%m-%d}; {p.visits} visit(s)")
    if p.notes:
        print(f"notes: {p.notes}")
    print(f"current ROM: {_rom_text(p.rom)} deg")
    if latest is not None:
        tz, ty, pz, py = latest.angles_deg
        print(f"latest accepted model: visit {latest.visit} {latest.name}: TTJ {tz:.2f}, {ty:.2f} deg (cone "
              f"{_cone(latest.ci95_deg[0])}), STJ {pz:.2f}, {py:.2f} deg (cone {_cone(latest.ci95_deg[1])}); "
              f"{latest.model_hash[:19]}...")
    if not visits:
        print("no visits yet (ankle-ocp db import DIR --patient ID registers a session folder)")
        return 0
    print(f"{'visit':>5} {'date':<10}  {'ROM DF/PF/INV/EV':<19} {'TTJ tz, ty (cone)':<22} {'STJ pz, py (cone)':<22} "
          f"{'reps':>4} {'min':>5} {'track RMS/peak':>14} {'to envelope':>11}  runs")
    for v in visits:
        rom = "-" if v.rom is None else f"{v.rom.df:g}/{v.rom.pf:g}/{v.rom.inv:g}/{v.rom.ev:g}"
        if v.model is not None:
            tz, ty, pz, py = v.model.angles_deg
            ttj = f"{tz:.1f}, {ty:.1f} ({_cone(v.model.ci95_deg[0])})"
            stj = f"{pz:.1f}, {py:.1f} ({_cone(v.model.ci95_deg[1])})"
        else:
            ttj = stj = "-"
        track = "-" if v.rms_tracking_deg is None else f"{v.rms_tracking_deg:.2f}/{v.peak_tracking_deg:.2f}"
        near = "-" if v.closest_past_deg is None else f"{-v.closest_past_deg:.2f} in" if v.closest_past_deg <= 0 \
            else f"{v.closest_past_deg:.2f} PAST"
        print(f"{v.number:>5} {v.date:%Y-%m-%d}  {rom:<19} {ttj:<22} {stj:<22} {v.reps:>4} {v.exercise_min:>5.1f} "
              f"{track:>14} {near:>11}  {', '.join(v.outcomes) or '-'}")
    reported = [v for v in visits if v.reports]
    print("reports (kept in the record's store; the latest of each visit first):" if reported else
          f"no reports in the record yet ('ankle-ocp report DIR --patient {p.pid}' keeps one)")
    for v in reported:
        for f in reversed(v.reports):
            print(f"  visit {v.number}: {f.name} version {f.version}{' (latest)' if f is v.reports[-1] else ''}, "
                  f"{f.added_at:%Y-%m-%d %H:%M} UTC: {store.path(f.sha256)}")
    return 0


def rom_cmd(args: argparse.Namespace) -> int:
    with _open(args) as rec:
        rec.record_rom(args.pid, args.rom, visit=args.visit)
        now = rec.current_rom(args.pid)
    print(f"patient {args.pid}: ROM {_rom_text(args.rom)} deg recorded" + (f" at visit {args.visit}" if args.visit else "")
          + f"; current ROM {_rom_text(now)} deg")
    return 0
