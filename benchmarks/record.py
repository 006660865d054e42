"""The patient record at clinic scale (issue 29): 10,000 patients x 50 visits in SQLite, then
``patient show`` and ``progress`` of one patient (the queries, and the whole command as a user types
it), registering a visit, and the database size per visit; against plain file reads of the same
patient's 50 session folders in the same run (the peer: what those commands would read without a
record).

The population is written straight into the record's tables with bulk inserts (the same schema,
migrated by the record itself; every visit with its ROM, two acquisitions, two identifications,
a plan, a run, eleven files (a report among them) and an audit entry, each file row a distinct sha256), since registering
500,000 real session folders one by one would take days; the visits the script times are real
session folders, registered through the API. The store holds only those real folders' files.

    .venv/bin/python benchmarks/record.py [--patients 10000] [--visits 50] [--out DIR] [--keep]
"""
from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import shutil
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ankle_ocp.app.record import open_record  # noqa: E402
from ankle_ocp.app.record.api import read_folder  # noqa: E402
from ankle_ocp.app.record.chain import GENESIS, chain_hash  # noqa: E402
from ankle_ocp.app.record.progress import build_progress  # noqa: E402
from ankle_ocp.app.session_folder import FILES, TWO_STAGE_FILES  # noqa: E402
from ankle_ocp.app.workflow import run_demo  # noqa: E402
from ankle_ocp.formats.runlog import read_run_log, tracking_stats  # noqa: E402
from ankle_ocp.model import PatientModel  # noqa: E402
from ankle_ocp.rom import Rom  # noqa: E402

NAMES = [FILES[k] for k in ("model", "protocol", "plan", "plan_summary", "run_log", "report")] + list(TWO_STAGE_FILES.values())
CHUNK = 20_000


def _sha(*parts) -> str:
    return hashlib.sha256("/".join(map(str, parts)).encode()).hexdigest()


def populate(rec, patients: int, visits: int) -> float:
    """Bulk rows for ``patients`` x ``visits`` into the record; returns the seconds it took."""
    t0 = time.perf_counter()
    start = dt.datetime(2025, 1, 6, 9, 0, tzinfo=dt.timezone.utc)
    cols = {"patients": "id, pid, side, notes, created_at",
            "visits": "id, patient_id, number, date, folder, digest, created_at",
            "files": "sha256, size, created_at",
            "visit_files": "visit_id, name, version, sha256, added_at",
            "roms": "patient_id, visit_id, df, pf, inv, ev, measured_at, source",
            "acquisitions": "patient_id, visit_id, session_sha256, name, n_samples, outcome, stop_reason, closest_what, "
                            "closest_value_deg, closest_past_deg, closest_margin_deg, created_at",
            "identifications": "patient_id, visit_id, model_sha256, name, model_hash, side, ttj_theta_z_deg, "
                               "ttj_theta_y_deg, stj_phi_z_deg, stj_phi_y_deg, ttj_ci95_deg, stj_ci95_deg, "
                               "covariance_json, n_samples, accepted, created_at",
            "plans": "id, patient_id, visit_id, plan_sha256, summary_sha256, protocol_sha256, plan_hash, model_hash, "
                     "rom_df, rom_pf, rom_inv, rom_ev, duration_s, reps, created_at",
            "runs": "patient_id, visit_id, plan_id, log_sha256, started_at, outcome, stop_reason, reps_done, exercise_s, "
                    "rms_tracking_deg, peak_tracking_deg, closest_what, closest_value_deg, closest_past_deg, "
                    "closest_margin_deg, created_at",
            "audit": "at, actor, action, patient, detail, prev_hash, hash"}
    sql = {t: f"INSERT INTO {t} ({c}) VALUES ({', '.join('?' * (c.count(',') + 1))})" for t, c in cols.items()}
    cov = json.dumps([[0.01, 0, 0, 0], [0, 0.02, 0, 0], [0, 0, 0.2, 0], [0, 0, 0, 5.0]])
    raw = rec.engine.raw_connection()
    try:
        cur = raw.cursor()
        cur.execute("BEGIN")
        buf: dict[str, list] = {t: [] for t in cols}

        def flush(force=False):
            if not force and len(buf["visit_files"]) < CHUNK:      # the largest; all together, parents first
                return
            for t, rows in buf.items():
                if rows:
                    cur.executemany(sql[t], rows)
                    rows.clear()
        vid, prev = 0, GENESIS
        for p in range(1, patients + 1):
            pid, side = f"P{p:05d}", "right" if p % 3 else "left"
            buf["patients"].append((p, pid, side, "", start))
            for k in range(1, visits + 1):
                vid += 1
                at = start + dt.timedelta(days=7 * (k - 1), minutes=p % 600)
                shas = {n: _sha(pid, k, n) for n in NAMES}
                buf["visits"].append((vid, p, k, at, f"/clinic/{pid}/visit-{k:02d}", _sha(pid, k), at))
                buf["files"].extend((s, 20_000, at) for s in shas.values())
                buf["visit_files"].extend((vid, n, 1, s, at) for n, s in shas.items())
                g = k / visits
                buf["roms"].append((p, vid, 10 + 8 * g, 25 + 20 * g, 15 + 15 * g, 8 + 6 * g, at, "visit"))
                for n in ("session_first.csv", "session_second.csv"):
                    buf["acquisitions"].append((p, vid, shas[n], n, 20, "complete", None, "EV", 8.0, -2.0, 1.0, at))
                mh = "sha256:" + _sha("model", pid, k)
                for n, ok in (("model_first.json", 0), ("model.json", 1)):
                    buf["identifications"].append((p, vid, shas[n], n, mh, side, 10.0, 79.0, 42.0, 22.0, 0.3 + g,
                                                   1.5 + g, cov, 38, ok, at))
                buf["plans"].append((vid, p, vid, shas["plan.csv"], shas["plan.summary.json"], shas["protocol.toml"],
                                     "sha256:" + _sha("plan", pid, k), mh, 10 + 8 * g, 25 + 20 * g, 15 + 15 * g,
                                     8 + 6 * g, 213.5, 25, at))
                buf["runs"].append((p, vid, vid, shas["run_log.csv"], at, "completed", None, 25, 202.4, 0.11, 0.35,
                                    "EV", 10.1, -4.9, 4.3, at))
                detail = json.dumps({"visit": k})
                h = chain_hash(prev, at, "bench@host", "register", pid, detail)
                buf["audit"].append((at, "bench@host", "register", pid, detail, prev, h))
                prev = h
            flush()
        flush(True)
        cur.execute("COMMIT")
        cur.close()
    finally:
        raw.close()
    return time.perf_counter() - t0


def best(fn, n: int = 5) -> float:
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)


def median_cmd(argv: list[str], n: int = 3) -> float:
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        subprocess.run(argv, check=True, capture_output=True, cwd=ROOT)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def peer_show(folders: list[Path]) -> list:
    """The peer: what ``patient show`` tells, from the 50 session folders themselves (model JSON,
    plan summary, run log: the axes, cones, dose and tracking of each visit)."""
    out = []
    for f in folders:
        m = PatientModel.load(f / FILES["model"])
        s = json.loads((f / FILES["plan_summary"]).read_text())
        lg = read_run_log(f / FILES["run_log"])
        out.append((m.theta_z_deg, m.ttj_ci95_deg, s["rom_deg"], tracking_stats(lg.numeric("tracking_err_deg"))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--patients", type=int, default=10_000)
    ap.add_argument("--visits", type=int, default=50)
    ap.add_argument("--out", type=Path, default=None,
                    help="work folder (default: a temporary one); a populated one is used again")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (to time again without populating)")
    args = ap.parse_args()
    work = args.out or Path(tempfile.mkdtemp(prefix="ankle-ocp-record-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ["ANKLE_OCP_STATE_DIR"] = str(work / "rig-state")
    db = work / "state" / "record.sqlite"
    try:
        print(f"one real session folder (ankle-ocp demo on the twin, made once) in {work} ...", flush=True)
        demo = work / "demo"
        if not (demo / FILES["run_log"]).is_file():
            demo = run_demo(demo, rig="sim", short=False, quiet=True).folder.root
        rec = open_record(str(db))
        n_visits = args.patients * args.visits
        with rec.engine.connect() as conn:
            have = conn.exec_driver_sql("SELECT COUNT(*) FROM visits").scalar()
        if have == 0:
            took = populate(rec, args.patients, args.visits)
            print(f"populated {args.patients:,} patients x {args.visits} visits in {took:.0f} s", flush=True)
        elif have < n_visits:
            raise SystemExit(f"{db} holds {have} visits, not {n_visits}: use another --out")
        else:
            print(f"reusing {db} ({have:,} visits; the registrations of an earlier run come on top)", flush=True)
        rec.engine.dispose()
        with sqlite3.connect(db) as c:                  # the WAL folded in: the size is the database's
            c.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        size = sum(p.stat().st_size for p in db.parent.glob("record.sqlite*"))
        print(f"database {size / 2**20:.0f} MiB = {size / n_visits / 1024:.2f} KiB per visit", flush=True)
        rec = open_record(str(db))
        pid = f"P{args.patients // 2:05d}"
        # the peer's 50 folders: real session folders of the same kind (the demo's, each visit its own copy)
        folders = []
        for k in range(args.visits):
            f = work / "folders" / f"v{k:02d}"
            f.mkdir(parents=True, exist_ok=True)
            for n in [FILES[x] for x in ("model", "plan_summary", "run_log")]:
                shutil.copy(demo / n, f / n)
            folders.append(f)
        t_peer = best(lambda: peer_show(folders), 3)
        t_show = best(lambda: (rec.patient(pid), rec.visits(pid), rec.latest_model(pid)))
        rows = rec.visits(pid)
        assert len(rows) == args.visits
        t_progress_q = best(lambda: rec.visits(pid))
        t_progress = best(lambda: build_progress(rec.patient(pid), rec.visits(pid), rec.loc.shown), 3)
        cli = [sys.executable, "-m", "ankle_ocp"]
        t_cmd_show = median_cmd(cli + ["patient", "show", pid, "--db", str(db)])
        t_cmd_progress = median_cmd(cli + ["progress", pid, "--db", str(db), "--out", str(work / "p.html"), "--force"])
        t_cmd_help = median_cmd(cli + ["--version"])
        # registering a visit: a real session folder (the demo's, default protocol) for a patient of the
        # populated record, through the API; first the folder read and checked (the formats' readers),
        # then the record's part (store + one transaction), as the pipeline does with what it made
        if not rec.patients("DEMO-001"):
            rec.add_patient("DEMO-001", "left", rom=Rom(20, 50, 35, 15))
        info = rec.patient("DEMO-001")
        regs, reads, fulls = [], [], []
        tag = time.time_ns()
        for k in range(5):
            f = work / "reg" / f"v{tag}-{k}"
            shutil.copytree(demo, f)
            for n in ("session_first.csv", "session_second.csv", "run_log.csv"):
                (f / n).write_text(f"# visit: {tag}-{k}\n" + (f / n).read_text())
            t = time.perf_counter()
            c = read_folder(f, info)
            t1 = time.perf_counter()
            r = rec.register_contents(c)
            t2 = time.perf_counter()
            assert r.new_visit and len(r.added) == len(NAMES)
            reads.append(t1 - t)
            regs.append(t2 - t1)
            fulls.append(t2 - t)
        plain_read = best(lambda: [(demo / n).read_bytes() for n in NAMES if (demo / n).is_file()])
        store = rec.store.check()
        rec.close()
        print()
        print(f"| operation ({args.patients:,} patients x {args.visits} visits, SQLite) | time | target | / plain file reads |")
        print("|---|---|---|---|")
        print(f"| peer: read the patient's {args.visits} session folders (model, summary, run log) | "
              f"{t_peer * 1000:.0f} ms | | 1 |")
        print(f"| `patient show`: the queries | {t_show * 1000:.1f} ms | <= 200 ms | {t_show / t_peer:.3f} |")
        print(f"| `progress`: the queries | {t_progress_q * 1000:.1f} ms | <= 200 ms | {t_progress_q / t_peer:.3f} |")
        print(f"| `progress`: queries + the six-panel picture + the HTML | {t_progress * 1000:.0f} ms | | {t_progress / t_peer:.2f} |")
        print(f"| `ankle-ocp patient show ID` (whole command, median of 3) | {t_cmd_show:.2f} s | <= 2 s | "
              f"{t_cmd_show / t_peer:.2f} |")
        print(f"| `ankle-ocp progress ID --out` (whole command) | {t_cmd_progress:.2f} s | <= 2 s | "
              f"{t_cmd_progress / t_peer:.2f} |")
        print(f"| `ankle-ocp --version` (Python and the CLI's start alone) | {t_cmd_help:.2f} s | | |")
        print(f"| register a visit: store + transaction (median of 5) | {statistics.median(regs) * 1000:.1f} ms | "
              f"<= 50 ms | {statistics.median(regs) / plain_read:.1f} x reading its {len(NAMES)} files |")
        print(f"| register a visit: reading and checking its files first (`db import`) | "
              f"{statistics.median(reads) * 1000:.0f} ms | | |")
        print(f"| register a visit: whole `db import` of one folder in-process | {statistics.median(fulls) * 1000:.0f} ms | | |")
        print(f"| plain read of the visit's {len(NAMES)} files (bytes only) | {plain_read * 1000:.2f} ms | | |")
        print(f"| database size per visit | {size / n_visits / 1024:.2f} KiB | | |")
        print(f"\nload average during the timings (1, 5, 15 min): {', '.join(f'{x:.1f}' for x in os.getloadavg())} "
              f"on {os.cpu_count()} cores")
        print(f"store after the registrations: {store.files} files, {len(store.bad)} not matching their sha256")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"kept {work}")


if __name__ == "__main__":
    main()
