"""Accuracy of the designed session and of its refinement by a therapy run, over a population of patients.

    .venv/bin/python benchmarks/accuracy.py [--patients 24] [--workers 2] [--rig sim|emulator] [--no-therapy]
                                            [--two-stage] [--out DIR] [--seed 31] [--scheduler tcp://HOST:PORT]

The product's own path, one patient per task on the project's engine
(:func:`ankle_ocp.app.study.engine.run_tasks`, Dask): ``ankle-ocp session --rig sim --sim-fast``
(called in-process for its typed stop reason; ``--two-stage``: ``ankle-ocp session --two-stage`` as a
subprocess; the nominal twin, simulated time; ``--rig emulator``: the real firmware under simavr, real time),
60 s budget, default ROM, the patient's hidden axes and foot; then the first therapy run of the
default protocol (``ankle-ocp plan DIR``, ``ankle-ocp run DIR``) and ``ankle-ocp identify`` of the
run log together with the sessions (where ``identify`` refuses to combine them, of the run log
alone, as the row's ``mode`` says). Each command is a subprocess, as a clinician would type it.

Patients: the first eight are the prior's tails, each axis angle 2 sd above and below the mean of
:data:`ankle_ocp.anatomy.AXIS_PRIOR_MEAN_DEG` (both feet, alternating); the rest are drawn from the
prior (a random foot each), seed ``--seed``.

Per patient: the worst axis error (the larger of the TTJ and STJ angle to the hidden axis), each
axis' reported 95 % cone and whether it holds the hidden axis, the Cramér-Rao bound at the hidden
axes of what was acquired (the sessions' poses, a δ pair per session marginalised under identify's
prior, :func:`benchmarks.research.crb_sessions`; with the run: plus the run log's distinct encoder
cells under uniform quantisation, each counted once), the number of acquisition stages, the
simulated acquisition time and the wall time of the commands. The table gives the median and the
95th percentile of the worst axis error and of its bound, and the cone coverage with its 95 %
Clopper-Pearson interval. Rows are kept in ``DIR/rows`` (an interrupted run resumes).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ankle_ocp.anatomy import AXIS_PRIOR_MEAN_DEG, AXIS_PRIOR_SD_DEG  # noqa: E402
from ankle_ocp.app.study.engine import one_line, run_tasks  # noqa: E402

#: the issue's targets (degrees): 95th percentile of the worst axis error after the session and
#: after the first therapy run, and the median
TARGET_P95_SESSION, TARGET_P95_RUN, TARGET_MEDIAN = 0.15, 0.10, 0.08
#: session folder files of the acquisitions, in order (the sessions identify combines)
SESSION_GLOB = "session_*.csv"


def population(n: int, seed: int) -> list[dict]:
    """The benchmark's patients: eight 2-sd tails of the prior (both feet), then draws from it."""
    mu, sd = np.asarray(AXIS_PRIOR_MEAN_DEG, float), np.asarray(AXIS_PRIOR_SD_DEG, float)
    out = []
    for j in range(min(n, 8)):
        a = mu.copy()
        a[j // 2] += (2.0 if j % 2 == 0 else -2.0) * sd[j // 2]
        side = "right" if (j + j // 2) % 2 == 0 else "left"
        out.append({"key": f"tail{j}", "kind": "tail 2 sd", "axes": a.round(3).tolist(), "side": side})
    rng = np.random.default_rng([seed, 31])
    for k in range(8, n):
        a = mu + rng.standard_normal(4) * sd
        side = "left" if rng.uniform() < 0.5 else "right"
        out.append({"key": f"draw{k}", "kind": "prior draw", "axes": a.round(3).tolist(), "side": side})
    return out


def _cli(args: list[str], log: Path) -> tuple[int, float, str]:
    """One ``ankle-ocp`` command as a subprocess: (exit code, wall s, last line of stderr)."""
    t0 = time.perf_counter()
    with open(log, "a") as fh:
        fh.write(f"$ ankle-ocp {' '.join(args)}\n")
        fh.flush()
        p = subprocess.run([sys.executable, "-m", "ankle_ocp", *args], cwd=REPO, stdout=fh, stderr=subprocess.PIPE,
                           text=True, env={**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
        fh.write(p.stderr)
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    return p.returncode, time.perf_counter() - t0, err[-1] if err else ""


def _axes_errors(model_path: Path, axes, side: str) -> dict:
    from ankle_ocp.model import PatientModel, axis_angle_between_deg

    m = PatientModel.load(model_path)
    truth = PatientModel(*axes, side=side)
    out = {}
    for k, u, v, ci in (("ttj", m.ttj_axis(), truth.ttj_axis(), m.ttj_ci95_deg),
                        ("stj", m.stj_axis(), truth.stj_axis(), m.stj_ci95_deg)):
        e = float(axis_angle_between_deg(u, v))
        out[f"{k}_err"], out[f"{k}_ci95"] = e, float(ci)
        out[f"{k}_inside"] = bool(e <= ci)
    out["worst"] = max(out["ttj_err"], out["stj_err"])
    alt = (m.extra.get("fit") or {}).get("gauss_newton_ci95_deg")
    if alt:                                       # the model's own cones a joint fit records beside the sandwich's
        out.update(ttj_alt=float(alt["ttj"]), stj_alt=float(alt["stj"]))
    return out


def _rig_axes_deg(axes, side: str) -> list[float]:
    from identification.fit import rig_frame_angles

    return np.degrees(rig_frame_angles(tuple(axes), side)).tolist()


def _cells(psi, theta, phi) -> np.ndarray:
    """The distinct encoder cells (ψ, θ, φ counts) of telemetry rows, as readings (deg)."""
    from ankle_ocp.encoders import EncoderModel

    e = EncoderModel.paper()
    c = np.column_stack([np.round(np.asarray(psi) / e.gimbal_step_deg), np.round(np.asarray(theta) / e.gimbal_step_deg),
                         np.round(np.asarray(phi) / e.platform_step_deg)])
    u = np.unique(c, axis=0)
    return u * np.array([e.gimbal_step_deg, e.gimbal_step_deg, e.platform_step_deg])


def _bound(axes, side: str, sessions: list[Path], run_log: Path | None = None) -> dict:
    """CRB (deg) at the hidden axes of what was acquired: the stop-and-go sessions' poses (a δ pair
    each, marginalised under identify's prior), plus the distinct encoder cells of every continuous
    record (sweeps, the run log) under uniform quantisation, each counted once."""
    from ankle_ocp.chain import ChainModel, decompose_orientations
    from ankle_ocp.encoders import EncoderModel
    from ankle_ocp.formats.runlog import read_run_log
    from ankle_ocp.formats.session import CONTINUOUS, read_session
    from benchmarks.research import crb_sessions
    from identification.fisher import axis_variances, information

    rig = _rig_axes_deg(axes, side)
    read = [read_session(p) for p in sessions]
    pats = [np.column_stack([s.psi_deg, s.theta_deg]) for s in read if s.header.acquisition != CONTINUOUS]
    rows = [np.column_stack([s.psi_deg, s.theta_deg, s.phi_deg]) for s in read if s.header.acquisition == CONTINUOUS]
    if run_log is not None:
        log = read_run_log(run_log)
        ok = log.fault == 0
        rows.append(np.column_stack([log.psi_deg[ok], log.theta_deg[ok], log.phi_deg[ok]]))
    F = np.linalg.inv(crb_sessions(rig, pats, EncoderModel.paper(rest="edge-outward")).cov_rad2) if pats \
        else np.zeros((4, 4))
    n_cells = 0
    for r in rows:
        cells = _cells(r[:, 0], r[:, 1], r[:, 2])
        n_cells += len(cells)
        q, _ = decompose_orientations(ChainModel.from_angles(np.radians(rig)), cells[:, 0], cells[:, 1], cells[:, 2])
        F = F + information(rig, cells[:, :2], EncoderModel.paper(), np.column_stack([q, np.radians(cells[:, 2])]))
    vt, vs = axis_variances(np.linalg.inv(F), np.radians(rig))
    t, s = math.degrees(math.sqrt(vt)), math.degrees(math.sqrt(vs))
    return {"crb_ttj": t, "crb_stj": s, "crb_worst": max(t, s), "cells": n_cells}


def _acquisitions(folder: Path) -> list[Path]:
    """The folder's recorded acquisitions, in the order they were made (not the ones set aside)."""
    found = [p for p in folder.glob(SESSION_GLOB) if p.suffixes == [".csv"]]
    return sorted(found, key=lambda p: p.stat().st_mtime)


def _acq_seconds(sessions: list[Path]) -> float:
    from ankle_ocp.formats.session import read_session

    total = 0.0
    for p in sessions:
        s = read_session(p)
        total += float(s.t_s[-1]) if s.t_s is not None and len(s.t_s) else math.nan
    return total


def staged_session(folder: Path, rig: str, axes, side: str, state: Path) -> tuple[int, str]:
    """``ankle-ocp session`` (the pipeline's :class:`~ankle_ocp.app.pipeline.sessions.Staged`),
    called in-process for its typed stop reason and decisions, written to ``stages.json`` here.
    Returns (exit code, the stop's reason)."""
    from ankle_ocp.app.pipeline import Outcome, RigSpec, SessionRequest, session
    from ankle_ocp.errors import AnkleOcpError

    spec = RigSpec(rig, tuple(axes), side, sim_fast=rig == "sim", state_dir=str(state), home_first=lambda text: True)
    try:
        res = session(SessionRequest(folder, spec, force=True, staged=True))
    except AnkleOcpError as exc:
        return exc.exit_code, str(exc)
    if res.outcome is not Outcome.COMPLETED:
        return res.stop.exit_code, res.stop.reason
    (folder / "stages.json").write_text(json.dumps({"stopped_because": res.stopped_because.value,
                                                    "stages": list(res.decisions)}, indent=1))
    return 0, ""


def one_patient(patient: dict, rig: str, workdir: str, therapy: bool, staged: bool = True) -> dict:
    """Session (and therapy run, and its refinement) of one patient; a failed command is a row that says so."""
    folder = Path(workdir) / patient["key"]
    folder.mkdir(parents=True, exist_ok=True)
    log = folder / "commands.log"
    axes, side = patient["axes"], patient["side"]
    ax = ",".join(f"{a:g}" for a in axes)
    rig_args = ["--rig", rig, f"--sim-axes={ax}", "--side", side, "--home", "--confirm",
                "--state-dir", str(folder / "state")] + (["--sim-fast"] if rig == "sim" else [])
    row = {**patient, "rig": rig}
    sess = folder / "session"
    t0 = time.perf_counter()
    if staged:
        rc, err = staged_session(sess, rig, axes, side, folder / "state")
    else:
        rc, _, err = _cli(["session", "--two-stage", *rig_args, "--out", str(sess), "--force"], log)
    row["session_wall_s"] = time.perf_counter() - t0
    if (sess / "stages.json").exists():
        row["stages_record"] = json.loads((sess / "stages.json").read_text())
    if rc != 0 or not (sess / "model.json").exists():
        row["session_failed"] = one_line(f"exit {rc}: {err}")
        return row
    acq = _acquisitions(sess)
    row.update(stages=len(acq), samples=int(sum(1 for p in acq for ln in p.read_text().splitlines()
                                                if ln and not ln.startswith("#")) - len(acq)),
               acq_s=_acq_seconds(acq))
    row["session"] = {**_axes_errors(sess / "model.json", axes, side), **_bound(axes, side, acq)}
    if "stages_record" in row:
        row["session"]["stopped_because"] = row["stages_record"]["stopped_because"]
    if not therapy:
        return row
    rc, wall_p, err = _cli(["plan", str(sess), "--force"], log)
    if rc != 0:
        row["run_failed"] = one_line(f"plan exit {rc}: {err}")
        return row
    rc, wall_r, err = _cli(["run", str(sess), *rig_args, "--force"], log)
    row["run_wall_s"] = wall_p + wall_r
    if rc != 0 or not (sess / "run_log.csv").exists():
        row["run_failed"] = one_line(f"run exit {rc}: {err}")
        return row
    out = sess / "model_run.json"
    rc, wall_i, err = _cli(["identify", *map(str, acq), str(sess / "run_log.csv"), "--side", side, "--out", str(out),
                            "--previous", str(sess / "model.json"), "--force"], log)
    mode = "sessions + run log"
    if rc == 2:                                    # identify refuses to combine them: the run log alone
        mode = f"run log alone ({one_line(err, 120)})"
        rc, wall_i, err = _cli(["identify", str(sess / "run_log.csv"), "--side", side, "--out", str(out), "--force"],
                               log)
    row["identify_run_wall_s"] = wall_i
    if rc != 0:
        row["run_failed"] = one_line(f"identify exit {rc}: {err}")
        return row
    row["run"] = {**_axes_errors(out, axes, side), **_bound(axes, side, acq if mode.startswith("sessions") else [],
                                                               sess / "run_log.csv"), "mode": mode}
    extra = json.loads(out.read_text())
    if "refinement" in extra:                      # the identification's typed verdict on the refinement
        row["run"]["refinement"] = extra["refinement"]
    return row


# --- the table ------------------------------------------------------------------------------

def clopper_pearson(k: int, n: int, conf: float = 0.95) -> tuple[float, float]:
    from scipy.stats import beta  # local import: only the table needs it

    a = (1 - conf) / 2
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def _pct(x, q) -> float:
    return float(np.percentile(x, q)) if len(x) else math.nan


def summarise(rows: list[dict], stage: str) -> dict | None:
    done = [r[stage] for r in rows if stage in r]
    if not done:
        return None
    worst = np.array([d["worst"] for d in done])
    crb = np.array([d["crb_worst"] for d in done])
    inside = [d[f"{a}_inside"] for d in done for a in ("ttj", "stj")]
    k, n = int(sum(inside)), len(inside)
    return {"n": len(done), "failed": len(rows) - len(done), "median": float(np.median(worst)), "p95": _pct(worst, 95),
            "max": float(worst.max()), "crb_median": float(np.median(crb)), "crb_p95": _pct(crb, 95),
            "coverage": k / n, "coverage_ci": clopper_pearson(k, n),
            "cov_ttj": float(np.mean([d["ttj_inside"] for d in done])),
            "cov_stj": float(np.mean([d["stj_inside"] for d in done])),
            "cone_ttj": float(np.median([d["ttj_ci95"] for d in done])),
            "cone_stj": float(np.median([d["stj_ci95"] for d in done]))}


def print_table(rows: list[dict], wall_s: float, args) -> None:
    print(f"\n{len(rows)} patients ({sum(r['kind'] == 'tail 2 sd' for r in rows)} prior tails at 2 sd), rig "
          f"{args.rig}{' --sim-fast' if args.rig == 'sim' else ''}, ankle-ocp session defaults (60 s budget); "
          f"{wall_s:.0f} s wall on {args.workers} worker(s)\n")
    print("| after | patients (failed) | worst axis error median ° | p95 ° | max ° | CRB worst median ° | CRB p95 ° | "
          "in 95 % cone: both axes (CP 95 %) | TTJ | STJ | median cone TTJ / STJ ° |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for stage, name in (("session", "session"), ("run", "first therapy run")):
        s = summarise(rows, stage)
        if s is None:
            continue
        lo, hi = s["coverage_ci"]
        print(f"| {name} | {s['n']} ({s['failed']}) | {s['median']:.3f} | {s['p95']:.3f} | {s['max']:.3f} | "
              f"{s['crb_median']:.3f} | {s['crb_p95']:.3f} | {100 * s['coverage']:.1f} % ({100 * lo:.1f}–{100 * hi:.1f}) | "
              f"{100 * s['cov_ttj']:.0f} % | {100 * s['cov_stj']:.0f} % | {s['cone_ttj']:.3f} / {s['cone_stj']:.3f} |")
    ok = [r for r in rows if "session" in r]
    if ok:
        st = [r["stages"] for r in ok]
        print(f"\nstages per session: median {np.median(st):g} (min {min(st)}, max {max(st)}); acquisition "
              f"{np.median([r['acq_s'] for r in ok]):.1f} s median (max {max(r['acq_s'] for r in ok):.1f}); session wall "
              f"{np.median([r['session_wall_s'] for r in ok]):.1f} s median"
              + (f"; identify with the run log {np.median([r['identify_run_wall_s'] for r in rows if 'run' in r]):.1f} s "
                 "wall median" if any("run" in r for r in rows) else ""))
        why = [r["session"].get("stopped_because") for r in ok if r["session"].get("stopped_because")]
        if why:
            print("session stopped because: " + ", ".join(f"{w} {why.count(w)}" for w in sorted(set(why))))
    verdicts = [r["run"]["refinement"]["verdict"] for r in rows if "refinement" in r.get("run", {})]
    if verdicts:
        print("refinement of the session's model by the run: "
              + ", ".join(f"{v} {verdicts.count(v)}" for v in sorted(set(verdicts))))
    for stage in ("session", "run"):
        alt = [r[stage] for r in rows if stage in r and "ttj_alt" in r[stage]]
        if alt:
            inside = [d[f"{a}_err"] <= d[f"{a}_alt"] for d in alt for a in ("ttj", "stj")]
            lo, hi = clopper_pearson(sum(inside), len(inside))
            print(f"{stage}: the model's own cones of the joint fits (fit.gauss_newton_ci95_deg, every row independent) "
                  f"hold the truth for {100 * np.mean(inside):.1f} % ({100 * lo:.1f}–{100 * hi:.1f}) of {len(inside)} axes")
    for stage, target in (("session", TARGET_P95_SESSION), ("run", TARGET_P95_RUN)):
        s = summarise(rows, stage)
        if s is not None:
            print(f"target {stage}: p95 {s['p95']:.3f} <= {target:g} {'met' if s['p95'] <= target else 'NOT met'}; "
                  f"median {s['median']:.3f} <= {TARGET_MEDIAN:g} {'met' if s['median'] <= TARGET_MEDIAN else 'NOT met'}")
    print("\n| patient | foot | axes (tz,ty,pz,py) | stages | acq s | session: TTJ / STJ error ° (cone) | CRB | "
          "after run: TTJ / STJ error ° (cone) | CRB | mode |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        head = f"| {r['key']} | {r['side']} | {','.join(f'{a:.1f}' for a in r['axes'])} |"
        if "session" not in r:
            print(f"{head} – | – | failed: {r.get('session_failed', '')} | | | | |")
            continue
        s = r["session"]
        cells = (f" {r['stages']} | {r['acq_s']:.1f} | {s['ttj_err']:.3f} ({s['ttj_ci95']:.3f}) / {s['stj_err']:.3f} "
                 f"({s['stj_ci95']:.3f}) | {s['crb_ttj']:.3f} / {s['crb_stj']:.3f} |")
        if "run" in r:
            u = r["run"]
            cells += (f" {u['ttj_err']:.3f} ({u['ttj_ci95']:.3f}) / {u['stj_err']:.3f} ({u['stj_ci95']:.3f}) | "
                      f"{u['crb_ttj']:.3f} / {u['crb_stj']:.3f} | {u['mode'][:40]} |")
        else:
            cells += f" {r.get('run_failed', '–')} | | |"
        print(head + cells)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=24)
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--rig", choices=("sim", "emulator"), default="sim")
    ap.add_argument("--no-therapy", action="store_true", help="the session only (no plan, run, refinement)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT")
    ap.add_argument("--out", type=Path, default=Path("/tmp/accuracy"), help="work folder (rows kept: resumes)")
    ap.add_argument("--only", default=None, help="comma-separated patient keys (e.g. tail0,draw9)")
    kind = ap.add_mutually_exclusive_group()
    kind.add_argument("--two-stage", action="store_true", help="ankle-ocp session --two-stage instead of the default")
    kind.add_argument("--staged", action="store_true", help="the default ankle-ocp session (accepted for the records)")
    args = ap.parse_args(argv)
    pop = population(args.patients, args.seed)
    if args.only:
        keep = set(args.only.split(","))
        pop = [p for p in pop if p["key"] in keep]
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    jobs = [(p["key"], (p, args.rig, str(args.out), not args.no_therapy, not args.two_stage)) for p in pop]
    rows = run_tasks(one_patient, jobs, args.out / "rows", workers=args.workers, scheduler=args.scheduler,
                     label="patients")
    print_table(rows, time.perf_counter() - t0, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
