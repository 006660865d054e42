"""Writes the fixture of the record's first schema (revision 0001): ``record-schema-0001.sqlite`` and
its store, from a session folder (``python -m tests.app.record.data.make_schema_0001 DEMO_FOLDER``).

Run once, when the first schema was the newest, and committed: the upgrade test migrates these
bytes. The rows are what the first schema held (no audit hashes); plan and run log are kept short
(their first 200 rows) so the fixture stays small: the test checks rows and hashes, not their figures.
"""
from __future__ import annotations

import datetime as dt
import hashlib
import json
import shutil
import sqlite3
import sys
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config

from ankle_ocp.app.record.db import MIGRATIONS

HERE = Path(__file__).parent


def main(folder: Path) -> None:
    db, store = HERE / "record-schema-0001.sqlite", HERE / "record-schema-0001-store"
    db.unlink(missing_ok=True)
    shutil.rmtree(store, ignore_errors=True)
    eng = sa.create_engine(f"sqlite:///{db}")
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    files = {}
    for name in ("model.json", "session_first.csv", "session_second.csv", "plan.summary.json", "protocol.toml",
                 "plan.csv", "run_log.csv"):
        data = (folder / name).read_bytes()
        if name in ("plan.csv", "run_log.csv"):
            data = b"".join(data.splitlines(keepends=True)[:200])
        sha = hashlib.sha256(data).hexdigest()
        (store / sha[:2]).mkdir(parents=True, exist_ok=True)
        (store / sha[:2] / sha[2:]).write_bytes(data)
        files[name] = sha
    model = json.loads((folder / "model.json").read_text())
    t0 = dt.datetime(2026, 11, 2, 9, 30)
    with eng.begin() as c:
        cfg.attributes["connection"] = c
        command.upgrade(cfg, "0001")
        ex = c.exec_driver_sql
        ex("INSERT INTO patients (id, pid, side, notes, created_at) VALUES (1, 'P0001', 'left', 'first schema', ?)", (t0,))
        ex("INSERT INTO roms (patient_id, visit_id, df, pf, inv, ev, measured_at, source) VALUES (1, NULL, 15, 30, 20, 10, ?, 'intake')", (t0,))
        for sha in files.values():
            ex("INSERT INTO files (sha256, size, created_at) VALUES (?, ?, ?)", (sha, (store / sha[:2] / sha[2:]).stat().st_size, t0))
        for k in (1, 2):
            at = t0 + dt.timedelta(days=7 * (k - 1))
            ex("INSERT INTO visits (id, patient_id, number, date, folder, digest, created_at) VALUES (?, 1, ?, ?, ?, ?, ?)",
               (k, k, at, f"/clinic/P0001/visit{k}", hashlib.sha256(f"visit {k}".encode()).hexdigest(), at))
            for name in ("model.json", "session_first.csv", "session_second.csv") + (("plan.csv", "plan.summary.json",
                                                                                     "protocol.toml", "run_log.csv") if k == 2 else ()):
                ex("INSERT INTO visit_files (visit_id, name, sha256) VALUES (?, ?, ?)", (k, name, files[name]))
            for name in ("session_first.csv", "session_second.csv"):
                ex("INSERT INTO acquisitions (patient_id, visit_id, session_sha256, name, n_samples, outcome, created_at) "
                   "VALUES (1, ?, ?, ?, 20, 'complete', ?)", (k, files[name], name, at))
            ex("INSERT INTO identifications (patient_id, visit_id, model_sha256, name, model_hash, side, ttj_theta_z_deg, "
               "ttj_theta_y_deg, stj_phi_z_deg, stj_phi_y_deg, ttj_ci95_deg, stj_ci95_deg, covariance_json, n_samples, "
               "accepted, created_at) VALUES (1, ?, ?, 'model.json', ?, 'left', ?, ?, ?, ?, ?, ?, NULL, 38, 1, ?)",
               (k, files["model.json"], "sha256:" + "ab" * 32, model["ttj"]["theta_z_deg"], model["ttj"]["theta_y_deg"],
                model["stj"]["phi_z_deg"], model["stj"]["phi_y_deg"], model["ttj"]["ci95_deg"], model["stj"]["ci95_deg"], at))
        at = t0 + dt.timedelta(days=7)
        ex("INSERT INTO plans (id, patient_id, visit_id, plan_sha256, summary_sha256, protocol_sha256, plan_hash, model_hash, "
           "rom_df, rom_pf, rom_inv, rom_ev, duration_s, reps, created_at) VALUES (1, 1, 2, ?, ?, ?, ?, ?, 15, 30, 20, 10, "
           "29.4, 3, ?)", (files["plan.csv"], files["plan.summary.json"], files["protocol.toml"], "sha256:" + "cd" * 32,
                           "sha256:" + "ab" * 32, at))
        ex("INSERT INTO runs (patient_id, visit_id, plan_id, log_sha256, outcome, stop_reason, reps_done, exercise_s, "
           "rms_tracking_deg, peak_tracking_deg, created_at) VALUES (1, 2, 1, ?, 'cut off', NULL, 0, 1.9, 0.08, 0.2, ?)",
           (files["run_log.csv"], at))
        for k, (action, pid) in enumerate((("patient add", "P0001"), ("register", "P0001"), ("register", "P0001"),
                                           ("rom", "P0001"))):
            ex("INSERT INTO audit (at, actor, action, patient, detail) VALUES (?, 'clinic@rig1', ?, ?, ?)",
               (t0 + dt.timedelta(days=k, minutes=k), action, pid, json.dumps({"k": k})))
    eng.dispose()
    with sqlite3.connect(db) as c:
        c.execute("PRAGMA journal_mode = DELETE")
    print(f"wrote {db} and {store}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
