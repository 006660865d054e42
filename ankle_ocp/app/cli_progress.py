"""``ankle-ocp progress ID --out progress.html``: a patient's course over the visits, as one HTML page."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from ankle_ocp.app.cliutil import add_db_option, output_path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("progress", help="a patient's progress over the visits as one HTML page (plots)",
                       description="ROM, axes with their 95 % cones, therapy dose (repetitions, minutes) and tracking "
                                   "quality over the patient's visits in the record, as plots in one self-contained "
                                   "HTML file (opens offline).")
    p.add_argument("pid", metavar="ID", help="the patient's pseudonymous id")
    p.add_argument("--out", required=True, metavar="FILE.html", help="the page to write")
    p.add_argument("--force", action="store_true", help="overwrite an earlier progress page")
    add_db_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ankle_ocp.app.record import open_record  # local import: sqlalchemy is loaded only by the commands of the record
    from ankle_ocp.app.record.progress import build_progress  # local import: with the record (sqlalchemy)
    out = output_path(args.out, args.force, "--out", kind="HTML report")
    with open_record(args.db) as rec:
        patient = rec.patient(args.pid)
        visits = rec.visits(args.pid)
        shown = rec.loc.shown
    html = build_progress(patient, visits, shown)
    tmp = Path(str(out) + ".tmp")
    tmp.write_text(html, encoding="utf-8")
    os.replace(tmp, out)
    print(f"wrote {out} ({len(visits)} visit(s) of patient {args.pid})")
    return 0
