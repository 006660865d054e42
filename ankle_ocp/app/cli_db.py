"""``ankle-ocp db import|export|check``: session folders into the record, one patient out, the record checked."""
from __future__ import annotations

import argparse
from pathlib import Path

from ankle_ocp.app.cliutil import add_db_option, date_arg, output_path, rom_arg
from ankle_ocp.app.session_folder import SessionFolder
from ankle_ocp.errors import BadInput, SolverFailure


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("db", help="the patient record: import session folders, export a patient, check the record",
                       description="The record's database and its file store: 'import' registers session folders "
                                   "(or a colleague's export), 'export' writes one patient's archive, 'check' hashes "
                                   "every stored file and reports the schema version.")
    ds = p.add_subparsers(dest="db_command", metavar="import|export|check", parser_class=type(p),
                          help="what to do with the record")
    ds.required = True
    i = ds.add_parser("import", help="register session folders (or a patient export) in the record",
                      description="Register each session folder as a visit of a patient (again: only what is new in it; "
                                  "nothing is ever registered twice), or import an archive written by 'db export'.")
    i.add_argument("paths", nargs="+", metavar="DIR|ARCHIVE", help="session folders, or archives of 'db export'")
    i.add_argument("--patient", default=None, metavar="ID",
                   help="the patient the folders belong to (default: the patient_id in each folder's model.json)")
    i.add_argument("--rom", type=rom_arg, default=None, metavar="DF,PF,INV,EV",
                   help="the ROM measured at this visit (degrees)")
    i.add_argument("--date", type=date_arg, default=None, metavar="YYYY-MM-DD",
                   help="when the visit took place (default: the model's date, else the session file's time)")
    i.set_defaults(func=import_cmd)
    e = ds.add_parser("export", help="write one patient's archive (every visit and file) for another record",
                      description="One .tar.gz with the patient, its visits, ROMs and every stored file, to be imported "
                                  "with 'ankle-ocp db import FILE' into another record.")
    e.add_argument("pid", metavar="ID", help="the patient's pseudonymous id")
    e.add_argument("--out", required=True, metavar="FILE.tar.gz", help="the archive to write")
    e.add_argument("--force", action="store_true", help="replace an earlier export of that name")
    e.set_defaults(func=export_cmd)
    c = ds.add_parser("check", help="hash every stored file; the schema version; the audit chain",
                      description="Every stored file hashed against its name, every reference found in the store, the "
                                  "audit's hash chain, the database's own integrity check, the schema revision. "
                                  "Exit 3 when anything is wrong.")
    c.set_defaults(func=check_cmd)
    for q in (i, e, c):
        add_db_option(q)


def _open(args):
    from ankle_ocp.app.record import open_record  # local import: sqlalchemy is loaded only by the commands of the record
    return open_record(args.db)


def _folder_patient(folder: Path) -> str | None:
    d = SessionFolder(folder).load_model_dict() if folder.is_dir() else None
    pid = d.get("patient_id") if isinstance(d, dict) else None
    return pid if isinstance(pid, str) and pid else None


def import_cmd(args: argparse.Namespace) -> int:
    from ankle_ocp.app.record.archive import import_archive, is_archive  # local import: sqlalchemy, with the record
    paths = [Path(x) for x in args.paths]
    for p in paths:
        if not p.exists():
            raise BadInput("no such folder or archive", file=str(p))
        if not p.is_dir() and not is_archive(p):
            raise BadInput("expected a session folder or an archive written by 'ankle-ocp db export'", file=str(p))
    with _open(args) as rec:
        if rec.migrated_from:
            print(f"record migrated from schema {rec.migrated_from} to {rec.revision()}")
        for p in paths:
            if p.is_dir():
                pid = args.patient or _folder_patient(p)
                if pid is None:
                    raise BadInput("no patient given (--patient ID) and no patient_id in its model.json", file=str(p))
                print(rec.register_session_folder(pid, p, rom=args.rom, date=args.date).line())
            else:
                if args.patient or args.rom or args.date:
                    raise BadInput("an export carries its patient, ROMs and dates: --patient, --rom and --date apply "
                                   "to session folders", file=str(p))
                for reg in import_archive(rec, p):
                    print(reg.line())
    return 0


def export_cmd(args: argparse.Namespace) -> int:
    from ankle_ocp.app.record.archive import write_archive  # local import: sqlalchemy, with the record
    out = Path(args.out)
    if not out.name.endswith((".tar.gz", ".tgz")) and not args.force:
        raise BadInput("this writes a .tar.gz archive; expected a name ending in .tar.gz (or --force)",
                       file=str(out), where="--out")
    out = output_path(out, args.force, "--out")
    with _open(args) as rec:
        rec.patient(args.pid)
        visits, files = write_archive(rec, args.pid, out)
    print(f"exported patient {args.pid}: {visits} visit(s), {files} file(s) -> {out} "
          f"(import it with: ankle-ocp db import {out})")
    return 0


def check_cmd(args: argparse.Namespace) -> int:
    with _open(args) as rec:
        if rec.migrated_from:
            print(f"record migrated from schema {rec.migrated_from} to {rec.revision()}")
        r = rec.check()
        print(f"record {rec.loc.shown}: schema revision {r.revision}; {r.patients} patient(s), {r.visits} visit(s); "
              f"store {rec.store.root}: {r.files} file(s)")
    print(f"  files: {r.files - len(r.bad)} match their sha256, {len(r.bad)} do not; {len(r.missing)} referenced "
          f"file(s) missing; {r.unreferenced} unreferenced (kept; a registration stopped before its commit)")
    if r.stale_tmp:
        print(f"  removed {r.stale_tmp} temporary file(s) of processes that are gone")
    print(f"  audit: {r.audit_entries} entries, chain " + ("unbroken" if r.audit_break is None
                                                         else f"broken at entry {r.audit_break}"))
    print(f"  database integrity: {r.integrity}")
    if not r.ok:
        what = [f"{len(r.bad)} damaged file(s) ({', '.join(b[:12] for b in r.bad[:3])})" if r.bad else "",
                f"{len(r.missing)} missing file(s) ({', '.join(m[:12] for m in r.missing[:3])})" if r.missing else "",
                f"the audit chain broken at entry {r.audit_break}" if r.audit_break is not None else "",
                f"integrity: {r.integrity}" if r.integrity != "ok" else ""]
        raise SolverFailure("the record failed its check: " + "; ".join(w for w in what if w))
    print("record ok")
    return 0
