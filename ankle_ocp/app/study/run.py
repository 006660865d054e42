"""``ankle-ocp study``: draw the patients, run every patient × arm on the engine, write the outputs.

The output folder holds ``rows/`` (one JSON per finished task, the resume state), ``study.csv``
(the tidy table), ``summary.html`` and ``study.json`` (the study's fingerprint: a folder keeps the
rows of one study only; more patients later only add rows).
"""
from __future__ import annotations

import json
from pathlib import Path

from ankle_ocp.app.study import engine
from ankle_ocp.app.study.engine import one_line
from ankle_ocp.app.study.spec import Study
from ankle_ocp.app.study.summary import write_outputs
from ankle_ocp.app.study.tasks import run_task, study_jobs
from ankle_ocp.errors import BadInput


def prepare(out: str | Path, study: Study) -> Path:
    """The output folder, refusing one that holds another study's rows."""
    d = Path(out)
    if d.exists() and not d.is_dir():
        raise BadInput("is a file, expected a folder for the study's outputs", file=str(d), where="--out")
    d.mkdir(parents=True, exist_ok=True)
    meta = d / "study.json"
    fp = study.fingerprint()
    if meta.exists():
        try:
            old = json.loads(meta.read_text(encoding="utf-8")).get("fingerprint")
        except (OSError, ValueError, AttributeError):
            old = None
        if old != fp:
            raise BadInput(f"holds the rows of another study (fingerprint {old}, this one {fp}); choose another "
                           "folder (rows already written are never replaced)", file=str(d), where="--out")
    elif any((d / "rows").glob("*.json")):
        raise BadInput("has rows but no study.json; choose another folder", file=str(d), where="--out")
    meta.write_text(json.dumps({"fingerprint": fp, "source": study.source}, indent=1) + "\n", encoding="utf-8")
    return d


def _failed(key: str, args: tuple, exc: BaseException) -> dict:
    study, patient, arm = args
    why = one_line(f"task failed on the cluster: {type(exc).__name__}: {exc}")
    return {"key": key, "row": {"patient": patient, "arm": arm, "seed": study.seed, "error": why}, "meta": {}}


def run_study(study: Study, out: str | Path, *, workers: int = 2, scheduler: str | None = None,
              processes: bool = True, progress: bool = True, client=None) -> dict:
    """Run (or resume) the study into ``out``; returns the rows, the timings and the output paths."""
    d = prepare(out, study)
    results = engine.run_tasks(run_task, study_jobs(study), d / "rows", client=client, workers=workers,
                               scheduler=scheduler, processes=processes, label="study", failed=_failed,
                               progress=progress)
    rows = [r["row"] for r in results]
    arms = [a.name for a in study.arms]
    notes = [f"{study.source}: {study.patients} patients ({study.prior} prior"
             + (f", {study.left_fraction:.0%} left feet" if study.left_fraction else "")
             + f"), {len(arms)} arms, acquisition budget {study.budget_s:g} s, seed {study.seed}; every acquisition "
             "on the digital twin (simulated clock), identified with ML."]
    table, html = write_outputs(d, rows, arms, study.reference, "ankle-ocp study", notes)
    return {"rows": rows, "meta": [r.get("meta", {}) for r in results], "table": table, "summary": html}
