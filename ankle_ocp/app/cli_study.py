"""``ankle-ocp study``: a declarative Monte-Carlo study over a population of patients, on Dask."""
from __future__ import annotations

import argparse

from ankle_ocp.app.study import engine
from ankle_ocp.app.study.run import run_study
from ankle_ocp.app.study.spec import MAX_PATIENTS, load_study


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 1 <= v <= MAX_PATIENTS:
        raise argparse.ArgumentTypeError(f"expected 1 to {MAX_PATIENTS}, got {v}")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("study", help="Monte-Carlo study of acquisition arms (and therapy) over a population of patients",
                       description="Draw patients from a prior, acquire each arm on the digital twin, identify, "
                                   "compare with the truth (and plan and run a protocol), one task per patient x arm "
                                   "on Dask; writes DIR/study.csv (a row per patient and arm) and DIR/summary.html. "
                                   "Re-running into the same DIR resumes: finished rows are kept.")
    p.add_argument("study", help="STUDY.toml (docs/formats.md#study-toml; an example: examples/study.toml)")
    p.add_argument("--out", required=True, help="output folder (created; resumed when it holds this study's rows)")
    p.add_argument("--patients", type=_count, default=None, help="number of patients (default: the study's)")
    engine.add_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    if args.patients is not None:
        study = study.with_patients(args.patients)
    res = run_study(study, args.out, workers=engine.check_workers(args.workers), scheduler=args.scheduler)
    failed = sum(bool(r.get("error")) for r in res["rows"])
    print(f"{len(res['rows'])} rows ({failed} failed) -> {res['table']}, {res['summary']}")
    return 0
