"""The study engine (``ankle-ocp study`` on Dask): same rows whatever runs them, overhead, lost workers.

One small study (``--patients`` patients × the paper's pattern and a 3×3 ±15° grid, each task 1-5 s of
acquisition on the twin's simulated clock and identification) is run

1. in a plain loop in this process (``run_task`` called directly: the peer);
2. on a LocalCluster of 1 and of 2 worker processes (``engine.run_tasks``): throughput (tasks/s), overhead
   per task against the plain loop, and whether the table is byte-identical to the loop's;
3. by the CLI in a subprocess killed with SIGKILL after a few rows, then run again (resume): table
   byte-identical to a fresh run, no row written twice;
4. on 2 workers, one of whose processes is killed with SIGKILL mid-study: the study completes with
   every row once, table byte-identical.

Run: ``.venv/bin/python benchmarks/study.py [--patients 6] [--skip-kill]``. Prints a Markdown table.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import os  # noqa: E402

# one BLAS thread here too, as dask's nanny gives every worker: the plain loop then computes the same bits
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import shutil
import signal
import subprocess
import tempfile
import threading
import time

from ankle_ocp.app.study import engine
from ankle_ocp.app.study.run import run_study
from ankle_ocp.app.study.spec import load_study
from ankle_ocp.app.study.summary import table_text
from ankle_ocp.app.study.tasks import run_task, study_jobs

STUDY = """[study]
patients = {patients}
seed = 3
[patients]
prior = "anatomical"
left_fraction = 0.3
[[arm]]
name = "paper"
pattern = "paper"
[[arm]]
name = "grid15"
pattern = "grid:15:3"
"""


def _count(rows: Path) -> int:
    return len(list(rows.glob("*.json"))) if rows.exists() else 0


def plain_loop(study) -> tuple[str, float, list[float]]:
    t0 = time.perf_counter()
    res = [run_task(*args) for _, args in study_jobs(study)]
    return table_text([r["row"] for r in res]), time.perf_counter() - t0, [r["meta"]["task_s"] for r in res]


def on_cluster(study, out: Path, workers: int) -> dict:
    """The engine alone (``engine.run_tasks``, rows written as they finish; the HTML summary, the same
    work whoever ran the tasks, left out of the clock)."""
    c0 = time.perf_counter()
    client = engine.open_client(workers)
    # workers import the task module before the clock starts (the plain loop has it imported too)
    client.run(lambda: __import__("ankle_ocp.app.study.tasks"))
    start_s = time.perf_counter() - c0
    try:
        t0 = time.perf_counter()
        res = engine.run_tasks(run_task, study_jobs(study), out / "rows", client=client, progress=False)
        wall = time.perf_counter() - t0
    finally:
        engine.close_client(client)
    return {"table": table_text([r["row"] for r in res]), "wall": wall, "start": start_s,
            "task_s": [r["meta"]["task_s"] for r in res]}


def killed_and_resumed(toml: Path, out: Path, after_rows: int) -> dict:
    cmd = [sys.executable, "-m", "ankle_ocp", "study", str(toml), "--out", str(out), "--workers", "2"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    rows = out / "rows"
    while p.poll() is None and _count(rows) < after_rows:
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGKILL)        # the whole run: client, scheduler and worker processes
    p.wait()
    before = {f.name: f.stat().st_mtime_ns for f in rows.glob("*.json")}
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    rewritten = sum(1 for f in rows.glob("*.json") if before.get(f.name, -1) not in (-1, f.stat().st_mtime_ns))
    return {"table": (out / "study.csv").read_text(), "kept": len(before), "rewritten": rewritten,
            "rc": r.returncode, "resume_s": time.perf_counter() - t0}


def worker_killed(study, out: Path) -> dict:
    client = engine.open_client(2)
    pids = client.run(os.getpid)
    killed = {}

    def killer():
        while _count(out / "rows") < 2:
            time.sleep(0.1)
        busy = [w for w, tasks in client.processing().items() if tasks]
        victim = busy[0] if busy else next(iter(pids))
        killed.update(worker=victim, pid=pids[victim], running=len(client.processing().get(victim, ())))
        os.kill(pids[victim], signal.SIGKILL)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    try:
        res = run_study(study, out, client=client, progress=False)
    finally:
        engine.close_client(client)
    keys = [k for k, _ in study_jobs(study)]
    files = sorted(f.stem for f in (out / "rows").glob("*.json"))
    return {"table": res["table"].read_text(), "killed": killed, "all_once": files == sorted(keys),
            "errors": sum(bool(r.get("error")) for r in res["rows"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=6)
    ap.add_argument("--skip-kill", action="store_true", help="only the identity and overhead figures")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="study-bench-"))
    toml = tmp / "study.toml"
    toml.write_text(STUDY.format(patients=args.patients))
    study = load_study(toml)
    n = len(study_jobs(study))
    print(f"study: {args.patients} patients x 2 arms = {n} tasks; {os.cpu_count()} CPUs; load {os.getloadavg()[0]:.1f}",
          flush=True)
    ref, loop_s, loop_tasks = plain_loop(study)
    print(f"  plain loop {loop_s:.1f} s", flush=True)
    runs = {w: on_cluster(study, tmp / f"w{w}", w) for w in (1, 2)}
    ref2, loop2_s, _ = plain_loop(study)       # the loop again: the machine's load drifts
    loop_mean = 0.5 * (loop_s + loop2_s)
    print("\n| run | wall s | tasks/s | wall / plain loop | engine overhead per task (wall − Σ task s / workers) "
          "| mean task s (timed in the task) | table identical to the loop |")
    print("|---|---|---|---|---|---|---|")
    print(f"| plain loop (twice, mean) | {loop_mean:.1f} | {n / loop_mean:.3f} | 1 | – | {sum(loop_tasks) / n:.2f} "
          f"| {'yes' if ref2 == ref else 'NO'} (second loop) |")
    for w, r in runs.items():
        mean_task = sum(r["task_s"]) / n
        per_task = (r["wall"] - sum(r["task_s"]) / w) / n
        print(f"| LocalCluster, {w} worker{'s' if w > 1 else ''} (+{r['start']:.1f} s start) | {r['wall']:.1f} "
              f"| {n / r['wall']:.3f} | {r['wall'] / loop_mean:.2f} | {per_task:+.3f} s ({100 * per_task / mean_task:+.1f} %) "
              f"| {mean_task:.2f} | {'yes' if r['table'] == ref else 'NO'} |")
    if args.skip_kill:
        return
    rk = killed_and_resumed(toml, tmp / "resumed", after_rows=max(2, n // 3))
    print(f"\nCLI killed (SIGKILL, whole process group) after {rk['kept']} of {n} rows, then run again: exit "
          f"{rk['rc']}, {rk['resume_s']:.1f} s, rows rewritten {rk['rewritten']}, table identical to the fresh run: "
          f"{'yes' if rk['table'] == ref else 'NO'}")
    wk = worker_killed(study, tmp / "killed")
    k = wk["killed"]
    print(f"Worker process {k.get('pid')} killed (SIGKILL) mid-study with {k.get('running')} task(s) on it: every row "
          f"exactly once: {'yes' if wk['all_once'] else 'NO'}, failed rows {wk['errors']}, table identical: "
          f"{'yes' if wk['table'] == ref else 'NO'}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
