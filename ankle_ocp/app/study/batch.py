"""``ankle-ocp identify --batch``: every session of a cohort identified on the engine, one model each.

Each session is one task (key: the session's path, size and modification time, and the options),
so a re-run skips the sessions already done. A session that cannot be identified (bad input, a
degenerate design, a solver failure) is a row of ``identify.csv`` with its exit code and message;
the other sessions go on.
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import hashlib
import json
import sys
from pathlib import Path

from ankle_ocp.app.cliutil import file_kind
from ankle_ocp.app.pipeline import IdentifyRequest, identify
from ankle_ocp.app.study import engine
from ankle_ocp.app.study.engine import one_line
from ankle_ocp.app.study.summary import table_text
from ankle_ocp.errors import AnkleOcpError, BadInput

#: fields of an identification request that are not the fit's (not in a session's task key)
_NOT_FIT = ("sessions", "out", "force", "write", "controls")


def find_sessions(spec: str) -> list[Path]:
    """Session CSVs in a folder (recursively; plans and run logs left out) or matching a glob."""
    p = Path(spec)
    found = sorted(p.rglob("*.csv")) if p.is_dir() else sorted(Path(f) for f in glob.glob(spec, recursive=True))
    sessions = [f for f in found if f.is_file() and (not p.is_dir() or file_kind(f) in ("session", None))]
    if not sessions:
        raise BadInput("no session CSV found (expected a folder of sessions or a glob such as 'cohort/*.csv')",
                       where="--batch")
    return sessions


def identify_task(template: IdentifyRequest, session: str, model_out: str) -> dict:
    """One session: identify and write its model; a failure becomes the row's status and message."""
    row: dict = {"session": session, "model": "", "status": "ok", "exit_code": 0, "error": ""}
    try:
        res = identify(dataclasses.replace(template, sessions=(session,), out=model_out, force=True))
    except AnkleOcpError as exc:
        row.update(status=type(exc).__name__, exit_code=exc.exit_code, error=str(exc))
    except Exception as exc:  # noqa: BLE001  (one bad session never stops the cohort)
        row.update(status="failed", exit_code=1, error=f"{type(exc).__name__}: {exc}")
    else:
        result, m = res.identification, res.model
        row.update(model=str(res.path), theta_z_deg=m.theta_z_deg, theta_y_deg=m.theta_y_deg, phi_z_deg=m.phi_z_deg,
                   phi_y_deg=m.phi_y_deg, ttj_sd_deg=float(result.sd_deg["ttj"]),
                   stj_sd_deg=float(result.sd_deg["stj"]), ttj_ci95_deg=float(result.ci95_deg["ttj"]),
                   stj_ci95_deg=float(result.ci95_deg["stj"]), n_samples=int(result.n_samples),
                   chi2_dof=float((m.extra.get("fit") or {}).get("residual_variance_ratio", float("nan"))),
                   warnings=" | ".join(res.warnings))
    row["error"] = one_line(row["error"])
    return {"row": row}


def _key(path: Path, options: dict) -> str:
    st = path.stat()
    h = hashlib.sha256(json.dumps([str(path.resolve()), st.st_size, st.st_mtime_ns, options], sort_keys=True,
                                  default=str).encode()).hexdigest()[:16]
    return f"identify-{h}"


def _failed(key: str, args: tuple, exc: BaseException) -> dict:
    return {"row": {"session": args[1], "model": "", "status": "failed", "exit_code": 1,
                    "error": one_line(f"task failed on the cluster: {type(exc).__name__}: {exc}")}}


def run_batch(args: argparse.Namespace, template: IdentifyRequest) -> int:
    """Identify every session of ``args.batch`` into the folder ``args.out``, each with the options
    of ``template``; exit 3 if any failed."""
    if args.session:
        raise BadInput("give either session files or --batch, not both", where="--batch")
    workers = engine.check_workers(args.workers)
    if not args.out:
        raise BadInput("--batch needs --out DIR (the output folder)", where="--out")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInput("is a file; with --batch, --out is the output folder", file=str(out), where="--out")
    sessions = find_sessions(args.batch)
    options = {f.name: getattr(template, f.name) for f in dataclasses.fields(IdentifyRequest)
               if f.name not in _NOT_FIT}
    models = out / "models"
    models.mkdir(parents=True, exist_ok=True)
    names: dict[str, int] = {}
    jobs = []
    for s in sessions:
        stem = s.stem if s.stem != "session" else f"{s.parent.name}_{s.stem}"
        names[stem] = names.get(stem, 0) + 1
        name = stem if names[stem] == 1 else f"{stem}_{names[stem]}"
        jobs.append((_key(s, options), (template, str(s), str(models / f"{name}.model.json"))))
    res = engine.run_tasks(identify_task, jobs, out / "rows", workers=workers,
                           scheduler=args.scheduler, label="identify", failed=_failed)
    rows = [r["row"] for r in res]
    table = out / "identify.csv"
    table.write_text(table_text(rows), encoding="utf-8")
    bad = [r for r in rows if r["status"] != "ok"]
    for r in bad:
        msg = r["error"] if r["session"] in r["error"] else f"{r['session']}: {r['error']}"
        print(f"ankle-ocp identify: {msg}", file=sys.stderr)
    print(f"{len(rows) - len(bad)} of {len(rows)} sessions identified -> {models}/, {table}")
    return 3 if bad else 0
