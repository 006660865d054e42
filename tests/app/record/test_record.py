"""The patient record on SQLite and PostgreSQL: patients, visits registered once, the store, the
schema and its migrations, export/import, and the bad input of issue 29."""
from __future__ import annotations

import json
import os
import shutil
import sqlite3
import stat
from pathlib import Path

import pytest
import sqlalchemy as sa

from ankle_ocp.app.record import open_record
from ankle_ocp.app.record.archive import import_archive, write_archive
from ankle_ocp.app.record.schema import HEAD, Base
from ankle_ocp.errors import BadInput
from ankle_ocp.model import PatientModel, model_hash
from ankle_ocp.rom import Rom
from tests.app.record.conftest import make_visit

FIXTURES = Path(__file__).with_name("data")


def test_patients_are_added_once_with_pseudonymous_ids(rec):
    p = rec.add_patient("P0042", "right", "post-sprain, week 2", Rom(15, 30, 20, 10))
    assert (p.pid, p.side, p.visits, p.rom) == ("P0042", "right", 0, Rom(15, 30, 20, 10))
    with pytest.raises(BadInput, match="already in the record"):
        rec.add_patient("P0042", "left")
    for bad, why in (("JohnSmith", "looks like a name"), ("Mary Jones", "pseudonymous id"),
                     ("../P1", "path separator"), ("a/b1", "path separator"), ("C:\\p1", "path separator"),
                     ("x", "pseudonymous id"), ("P" * 40 + "1", "pseudonymous id"), ("P1;DROP", "pseudonymous id")):
        with pytest.raises(BadInput, match=why):
            rec.add_patient(bad, "right")
    with pytest.raises(BadInput, match="expected one of right, left"):
        rec.add_patient("P0043", "both")
    with pytest.raises(BadInput, match="no patient 'P0099'"):
        rec.patient("P0099")
    with pytest.raises(BadInput, match="did you mean 'P0042'"):
        rec.patient("p0042")
    assert [p.pid for p in rec.patients()] == ["P0042"]        # nothing recorded half by the refusals
    assert [a["action"] for a in rec.audit()] == ["patient add"]


def test_a_session_folder_is_one_visit_registered_once(rec, demo, tmp_path):
    rec.add_patient("DEMO-001", "left", rom=Rom(20, 50, 35, 15))
    v1 = make_visit(demo.folder.root, tmp_path / "v1", 1)
    log = (v1 / "run_log.csv").read_bytes()
    (v1 / "run_log.csv").unlink()                                # registered after the session, before the run
    r = rec.register_session_folder("DEMO-001", v1)
    assert r.new_visit and r.visit == 1 and {"model.json", "plan.csv", "session_first.csv"} <= set(r.added)
    assert "report.html" in r.added and "run_log.csv" not in r.added
    again = rec.register_session_folder("DEMO-001", v1)
    assert not again.added and again.visit == 1 and "already registered as visit 1" in again.line()
    moved = tmp_path / "moved"
    shutil.copytree(v1, moved)                                   # the same folder elsewhere: the same visit
    assert not rec.register_session_folder("DEMO-001", moved).added
    (v1 / "run_log.csv").write_bytes(log)                        # the run made since: added to the visit
    r = rec.register_session_folder("DEMO-001", v1)
    assert r.added == ["run_log.csv"] and r.visit == 1 and not r.new_visit
    (v1 / "run_log.csv").write_bytes(log + b"# edited\n")      # recorded data is never replaced
    with pytest.raises(BadInput, match="run_log.csv differs from the run_log.csv registered for visit 1"):
        rec.register_session_folder("DEMO-001", v1)
    (v1 / "run_log.csv").write_bytes(log)
    rows = rec.visits("DEMO-001")
    assert len(rows) == 1
    v = rows[0]
    m = PatientModel.load(v1 / "model.json")
    assert v.model.model_hash == model_hash(m) and v.model.accepted
    assert v.model.angles_deg == pytest.approx((m.theta_z_deg, m.theta_y_deg, m.phi_z_deg, m.phi_y_deg))
    assert v.acquisitions == len(list(v1.glob("session_*.csv"))) > 2 and v.runs == 1 and v.outcomes == ("completed",)
    assert v.reps == 3 and 0.3 < v.exercise_min < 0.6                # the demo's short protocol: 3 reps, ~29 s
    assert 0.05 < v.rms_tracking_deg < 0.3 and v.closest_past_deg < 0
    assert rec.latest_model("DEMO-001").sha256 == v.model.sha256
    assert rec.store.read(v.model.sha256) == (v1 / "model.json").read_bytes()     # traceable to its bytes
    c = rec.check()
    assert c.ok and c.files == len(rec.visit_files("DEMO-001", 1)) > 11 and c.unreferenced == 0  # every stage's files
    assert c.audit_entries == 3 and c.revision == HEAD


def test_a_file_made_again_is_a_new_version_and_an_edited_recording_is_refused(rec, demo, tmp_path):
    """A report or plan made again is the next version of its name, the earlier kept; a second run's
    log (its own start) is another run; an edited session, pattern or run log is refused."""
    rec.add_patient("DEMO-001", "left", rom=Rom(20, 50, 35, 15))
    v1 = make_visit(demo.folder.root, tmp_path / "v1", 1)
    first = rec.register_session_folder("DEMO-001", v1)
    old_report = (v1 / "report.html").read_bytes()
    (v1 / "report.html").write_bytes(old_report.replace(b"</body>", b"<p>made again</p></body>"))
    r = rec.register_session_folder("DEMO-001", v1)
    assert r.added == ["report.html"] and r.versions == {"report.html": 2} and "report.html (version 2)" in r.line()
    reports = rec.visits("DEMO-001")[0].reports
    assert [f.version for f in reports] == [1, 2] and rec.store.read(reports[0].sha256) == old_report
    log = (v1 / "run_log.csv").read_text()
    started = next(ln for ln in log.splitlines() if ln.startswith("# started: "))
    (v1 / "run_log.csv").write_text(log.replace(started, "# started: 2031-01-01T10:00:00.000000+00:00"))
    r = rec.register_session_folder("DEMO-001", v1)                        # another run of the same plan
    assert r.added == ["run_log.csv"] and r.versions == {"run_log.csv": 2}
    v = rec.visits("DEMO-001")[0]
    assert v.runs == 2 and v.outcomes == ("completed", "completed") and v.reps == 6
    for name, edit in (("run_log.csv", lambda t: t + "# edited\n"), ("session_first.csv", None),
                       ("pattern_first.csv", lambda t: t.replace("\n", "\n# edited\n", 1))):
        text = (v1 / name).read_text()
        if edit is None:
            continue                                     # a changed session is another visit (its identity)
        (v1 / name).write_text(edit(text))
        with pytest.raises(BadInput, match=f"{name} differs from the {name} registered for visit 1"):
            rec.register_session_folder("DEMO-001", v1)
        (v1 / name).write_text(text)
    c = rec.check()
    assert c.ok and c.files == len(first.added) + 2 and c.unreferenced == 0


def test_a_folders_later_run_logs_are_registered_as_further_runs_of_its_plan(rec, demo, tmp_path):
    """The console names a visit's later runs run_log-2.csv, run_log-3.csv, ...: importing the folder
    registers each as another run of the folder's plan (the next version of its run_log.csv), once;
    a malformed one is refused before anything of the folder is stored."""
    rec.add_patient("DEMO-001", "left", rom=Rom(20, 50, 35, 15))
    v1 = make_visit(demo.folder.root, tmp_path / "v1", 1)
    log = (v1 / "run_log.csv").read_text()
    started = next(ln for ln in log.splitlines() if ln.startswith("# started: "))
    (v1 / "run_log-2.csv").write_text(log.replace(started, "# started: 2031-01-01T10:00:00.000000+00:00"))
    (v1 / "run_log-3.csv").write_text("t_s,psi_cmd_deg\nnot a number,1\n")
    with pytest.raises(BadInput, match="run_log-3.csv"):
        rec.register_session_folder("DEMO-001", v1)
    assert rec.visits("DEMO-001") == [] and rec.check().files == 0
    (v1 / "run_log-3.csv").unlink()
    r = rec.register_session_folder("DEMO-001", v1)
    assert "run_log.csv" in r.added and r.further == ["run_log-2.csv (run_log.csv version 2)"], r
    assert "run_log-2.csv (run_log.csv version 2)" in r.line()
    v = rec.visits("DEMO-001")[0]
    assert v.runs == 2 and v.outcomes == ("completed", "completed")
    again = rec.register_session_folder("DEMO-001", v1)
    assert not again.added and not again.further and "nothing added" in again.line()
    assert rec.visits("DEMO-001")[0].runs == 2
    (v1 / "plan.csv").rename(tmp_path / "plan.csv")
    with pytest.raises(BadInput, match="no plan.csv it ran"):
        rec.register_session_folder("DEMO-001", v1)


def test_registration_refuses_another_patients_or_foots_files_and_records_nothing(rec, demo, tmp_path):
    rec.add_patient("P0007", "left")
    rec.add_patient("P0008", "right")
    v = make_visit(demo.folder.root, tmp_path / "v", 1)
    with pytest.raises(BadInput, match="model of patient 'DEMO-001', not of 'P0007'"):
        rec.register_session_folder("P0007", v)
    v2 = make_visit(demo.folder.root, tmp_path / "v2", 2, patient_id="P0008")
    with pytest.raises(BadInput, match="left foot; patient P0008 is recorded with the right"):
        rec.register_session_folder("P0008", v2)
    with pytest.raises(BadInput, match="no patient 'P0009'"):
        rec.register_session_folder("P0009", v)
    with pytest.raises(BadInput, match="not a session folder"):
        rec.register_session_folder("P0007", tmp_path)
    with pytest.raises(BadInput, match="no such session folder"):
        rec.register_session_folder("P0007", tmp_path / "nowhere")
    edited = make_visit(demo.folder.root, tmp_path / "e", 3, patient_id="P0007")
    lines = (edited / "plan.csv").read_text().splitlines()
    k = len(lines) // 2
    cells = lines[k].split(",")
    cells[1] = f"{float(cells[1]) * 1.2:.9f}"
    lines[k] = ",".join(cells)
    (edited / "plan.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(BadInput, match="edited after planning"):
        rec.register_session_folder("P0007", edited)
    assert all(p.visits == 0 for p in rec.patients())
    assert rec.check().ok and rec.check().unreferenced == 0     # refused before anything was stored


def test_rom_history_and_the_current_rom(rec, demo, tmp_path):
    rec.add_patient("DEMO-001", "left", rom=Rom(10, 20, 15, 8))
    assert rec.current_rom("DEMO-001") == Rom(10, 20, 15, 8)
    rec.register_session_folder("DEMO-001", make_visit(demo.folder.root, tmp_path / "v1", 1), rom=Rom(12, 25, 18, 9))
    assert rec.current_rom("DEMO-001") == Rom(12, 25, 18, 9)
    rec.record_rom("DEMO-001", Rom(14, 28, 20, 10))
    assert rec.current_rom("DEMO-001") == Rom(14, 28, 20, 10)
    assert rec.visits("DEMO-001")[0].rom == Rom(12, 25, 18, 9)       # the visit keeps the ROM measured at it
    with pytest.raises(BadInput, match="has no visit 5"):
        rec.record_rom("DEMO-001", Rom(1, 1, 1, 1), visit=5)


def test_export_then_import_into_another_record_is_the_same_patient(rec, demo, tmp_path, backend):
    rec.add_patient("DEMO-001", "left", "week 1", Rom(20, 50, 35, 15))
    for k in (1, 2):
        rec.register_session_folder("DEMO-001", make_visit(demo.folder.root, tmp_path / f"v{k}", k),
                                    rom=Rom(14 + k, 40, 30, 12))
    report = tmp_path / "v2" / "report.html"
    report.write_text(report.read_text().replace("</body>", "<p>made again</p></body>"))
    assert rec.register_session_folder("DEMO-001", tmp_path / "v2").versions == {"report.html": 2}
    out = tmp_path / "p.tar.gz"
    # the first visit's files, the second visit's sessions (its other files are the first's), a report
    sessions = list((tmp_path / "v2").glob("session_*.csv"))
    assert write_archive(rec, "DEMO-001", out) == (2, len(rec.visit_files("DEMO-001", 1)) + len(sessions) + 1)
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    other = open_record(str(tmp_path / "other" / "record.sqlite"))
    regs = import_archive(other, out)
    assert [r.visit for r in regs] == [1, 2] and all(r.new_visit for r in regs)
    a, b = rec.visits("DEMO-001"), other.visits("DEMO-001")
    assert [(v.number, v.date, v.rom, v.model.model_hash, v.reps) for v in a] == \
        [(v.number, v.date, v.rom, v.model.model_hash, v.reps) for v in b]
    assert [[(f.version, f.sha256) for f in v.reports] for v in a] == [[(f.version, f.sha256) for f in v.reports] for v in b]
    assert [f.version for f in b[1].reports] == [1, 2]              # every version came along, in order
    assert other.patient("DEMO-001").notes == "week 1" and other.current_rom("DEMO-001") == rec.current_rom("DEMO-001")
    assert not any(r.added for r in import_archive(other, out))      # again: said, not doubled
    assert other.check().ok
    damaged = tmp_path / "bad.tar.gz"
    import io
    import tarfile
    with tarfile.open(out) as src, tarfile.open(damaged, "w:gz") as dst:
        for m in src.getmembers():
            data = src.extractfile(m).read()
            if m.name.startswith("files/") and b"psi_deg" in data:
                data = data.replace(b"0.0", b"1.0", 1)
            dst.addfile(m, io.BytesIO(data))
    third = open_record(str(tmp_path / "third" / "record.sqlite"))
    with pytest.raises(BadInput, match="do not match its sha256"):
        import_archive(third, damaged)
    assert third.patients() == []
    other.close()
    third.close()


def test_the_audit_is_append_only_and_chained(rec, db_url):
    rec.add_patient("P0001", "right")
    rec.add_patient("P0002", "left")
    with rec.engine.connect() as conn:
        for sql in ("UPDATE audit SET action = 'x'", "DELETE FROM audit"):
            with pytest.raises(sa.exc.DBAPIError, match="append-only"):
                with conn.begin():
                    conn.exec_driver_sql(sql)
    assert rec.check().audit_break is None and rec.check().audit_entries == 2


def test_files_are_readable_by_their_owner_only(tmp_path, demo):
    rec = open_record(str(tmp_path / "state" / "record.sqlite"))
    rec.add_patient("DEMO-001", "left")
    rec.register_session_folder("DEMO-001", make_visit(demo.folder.root, tmp_path / "v", 1))
    rec.close()
    state = tmp_path / "state"
    wrong = [str(p) for p in [state, *state.rglob("*")]
             if stat.S_IMODE(p.stat().st_mode) & 0o077]
    assert not wrong, wrong
    assert {p.name for p in state.iterdir()} >= {"record.sqlite", "store"}


def test_the_migrated_schema_is_the_models(rec):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext
    with rec.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diff == []


def test_a_record_of_a_newer_schema_is_refused_unchanged(db_url, tmp_path):
    open_record(db_url, store=str(tmp_path / "s")).close()
    eng = sa.create_engine(db_url if "://" in db_url else f"sqlite:///{db_url}")
    with eng.begin() as conn:
        conn.exec_driver_sql("UPDATE alembic_version SET version_num = '0099'")
    with pytest.raises(BadInput, match=r"made by a newer ankle-ocp \(schema revision 0099; this ankle-ocp knows up to "
                                       f"{HEAD}\\): upgrade ankle-ocp"):
        open_record(db_url, store=str(tmp_path / "s"))
    with eng.connect() as conn:
        assert conn.exec_driver_sql("SELECT version_num FROM alembic_version").scalar() == "0099"
    eng.dispose()


def test_a_database_of_the_first_schema_is_migrated_keeping_every_row(tmp_path):
    """The fixture was written by the first schema (revision 0001, tests/app/record/data/)."""
    db = tmp_path / "record.sqlite"
    shutil.copy(FIXTURES / "record-schema-0001.sqlite", db)
    shutil.copytree(FIXTURES / "record-schema-0001-store", tmp_path / "store")
    with sqlite3.connect(db) as c:
        assert c.execute("SELECT version_num FROM alembic_version").fetchone() == ("0001",)
        before = {t: c.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
                  for t in ("patients", "visits", "files", "identifications", "plans", "runs", "audit", "roms")}
    rec = open_record(str(db))
    assert rec.migrated_from == "0001" and rec.revision() == HEAD
    assert (tmp_path / "record.sqlite.schema-0001.bak").is_file()
    with rec.engine.connect() as conn:
        after = {t: conn.exec_driver_sql(f"SELECT COUNT(*) FROM {t}").scalar() for t in before}
    assert after == before and before["visits"] == 2 and before["audit"] == 4
    c = rec.check()
    assert c.ok and c.audit_entries == 4 and c.audit_break is None          # the old entries were chained
    v = rec.visits("P0001")
    assert [x.number for x in v] == [1, 2] and v[0].model is not None and v[1].runs == 1
    rec.add_patient("P0002", "left")                                       # and it goes on being used
    assert rec.check().audit_entries == 5 and rec.check().ok
    rec.close()


def test_a_database_of_the_second_schema_gets_file_versions_keeping_every_row(tmp_path):
    """The fixture of revision 0002 (tests/app/record/data/): each visit file becomes version 1, added
    when its visit was registered; a file made again after the upgrade is version 2."""
    db = tmp_path / "record.sqlite"
    shutil.copy(FIXTURES / "record-schema-0002.sqlite", db)
    shutil.copytree(FIXTURES / "record-schema-0001-store", tmp_path / "store")
    with sqlite3.connect(db) as c:
        files = c.execute("SELECT visit_id, name, sha256 FROM visit_files ORDER BY visit_id, name").fetchall()
        created = dict(c.execute("SELECT id, created_at FROM visits").fetchall())
    rec = open_record(str(db))
    assert rec.migrated_from == "0002" and rec.revision() == HEAD
    assert (tmp_path / "record.sqlite.schema-0002.bak").is_file()
    with rec.engine.connect() as conn:
        after = conn.exec_driver_sql("SELECT visit_id, name, sha256, version, added_at FROM visit_files "
                                     "ORDER BY visit_id, name").fetchall()
    assert [tuple(r[:3]) for r in after] == files and {r[3] for r in after} == {1}
    assert all(str(r[4])[:19] == str(created[r[0]])[:19] for r in after)
    c = rec.check()
    assert c.ok and c.audit_entries == 4 and c.unreferenced == 0
    assert [v.runs for v in rec.visits("P0001")] == [0, 1]
    rec.close()


def test_the_first_schema_migrates_on_postgresql(pg_server, tmp_path):
    """The same upgrade on the server: a database at revision 0001 with rows, then the newest schema."""
    from alembic import command
    from alembic.config import Config
    from tests.app.record.conftest import new_pg_database
    from ankle_ocp.app.record.db import MIGRATIONS
    url = new_pg_database(pg_server)
    eng = sa.create_engine(url)
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with eng.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0001")
        conn.exec_driver_sql("INSERT INTO patients (pid, side, notes, created_at) VALUES ('P0001', 'right', '', now())")
        for k in range(3):
            conn.exec_driver_sql("INSERT INTO audit (at, actor, action, patient, detail) VALUES "
                                 f"(now() + interval '{k} second', 'a@b', 'patient add', 'P0001', '{{}}')")
    eng.dispose()
    rec = open_record(url, store=str(tmp_path / "store"))
    assert rec.migrated_from == "0001" and rec.revision() == HEAD
    c = rec.check()
    assert c.ok and c.audit_entries == 3 and c.patients == 1
    rec.add_patient("P0002", "left")
    assert rec.check().audit_entries == 4 and rec.check().ok
    rec.close()


def test_an_unreachable_server_is_one_line_naming_host_and_port(tmp_path):
    from tests.app.record.conftest import _free_port
    port = _free_port()
    with pytest.raises(BadInput) as e:
        open_record(f"postgresql://clinic@127.0.0.1:{port}/record", store=str(tmp_path / "s"))
    msg = str(e.value)
    assert f"host 127.0.0.1, port {port}" in msg and "\n" not in msg and "Traceback" not in msg
    with pytest.raises(BadInput, match="no database driver for 'nosuchdb'"):
        open_record("nosuchdb://clinic@host/record", store=str(tmp_path / "s"))


def test_a_file_that_is_not_a_record_is_refused(tmp_path):
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as c:
        c.execute("CREATE TABLE t (x)")
    with pytest.raises(BadInput, match="not an ankle-ocp record"):
        open_record(str(other))
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all" * 100)
    with pytest.raises(BadInput, match="not an SQLite database"):
        open_record(str(junk))


PUMPS = """rest_s = 1
[rom_deg]
df = {df}
pf = 40
inv = 30
ev = 15

[[exercise]]
kind = "dfpf"
df_deg = {target}
pf_deg = 20
reps = 2
max_speed_dps = 20
"""


def test_saved_protocols_belong_to_the_patient_and_stay_inside_the_records_rom(rec, tmp_path):
    rec.add_patient("P0042", "right", rom=Rom(20, 40, 30, 15))
    rec.add_patient("P0043", "left", rom=Rom(25, 40, 30, 15))
    rec.add_patient("P0044", "left")                                     # no ROM entered yet
    ref = rec.save_protocol("P0042", "pumps", PUMPS.format(df=20, target=12))
    assert (ref.name, ref.versions) == ("pumps", 1)
    assert "df_deg = 12" in rec.protocol_path("P0042", "pumps").read_text()
    for text, where, why in ((PUMPS.format(df=20, target=25), "exercise[1].df_deg", "25 exceeds rom_deg.df = 20"),
                             (PUMPS.format(df=30, target=12), "rom_deg.df", "wider than patient P0042's current ROM"),
                             (PUMPS.format(df=20, target="'ten'"), "exercise[1].df_deg", "expected a number"),
                             ("rest_s = [", None, "not valid TOML")):
        with pytest.raises(BadInput, match=why) as ei:
            rec.save_protocol("P0042", "pumps", text)
        assert getattr(ei.value, "where", None) == where
    with pytest.raises(BadInput, match="has no ROM in the record"):
        rec.save_protocol("P0044", "pumps", PUMPS.format(df=20, target=12))
    with pytest.raises(BadInput, match="expected a name"):
        rec.save_protocol("P0042", "../x", PUMPS.format(df=20, target=12))
    assert [(r.name, r.versions) for r in rec.protocols("P0042")] == [("pumps", 1)]   # nothing saved by the refusals
    assert rec.protocols("P0043") == [] and rec.protocols("P0044") == []
    # a narrower ROM measured later: a protocol beyond it can no longer be saved; a new version within it can
    rec.record_rom("P0042", Rom(10, 40, 30, 15))
    with pytest.raises(BadInput, match="12 exceeds rom_deg.df = 10"):
        rec.save_protocol("P0042", "pumps", PUMPS.format(df=10, target=12))
    second = rec.save_protocol("P0042", "pumps", PUMPS.format(df=10, target=8))
    assert second.versions == 2 and second.sha256 != ref.sha256
    assert "df_deg = 8" in rec.protocol_path("P0042", "pumps").read_text()
    with pytest.raises(BadInput, match="no saved protocol 'other'"):
        rec.protocol_path("P0042", "other")
    assert rec.check().ok and rec.check().unreferenced == 0
    out = tmp_path / "p.tar.gz"
    write_archive(rec, "P0042", out)
    other = open_record(str(tmp_path / "other" / "record.sqlite"))
    import_archive(other, out)
    assert [(r.name, r.sha256) for r in other.protocols("P0042")] == [("pumps", second.sha256)]
    assert other.protocols("P0042")[0].versions == 2
    import_archive(other, out)                                            # again: not doubled
    assert other.protocols("P0042")[0].versions == 2
    other.close()


def test_a_folder_with_only_a_model_is_one_visit(rec, tmp_path):
    """A visit that reuses an earlier model (no acquisition): its model is its identity."""
    rec.add_patient("P0042", "right", rom=Rom(20, 40, 30, 15))
    folder = tmp_path / "v"
    folder.mkdir()
    PatientModel(10.0, 79.0, 42.0, 22.0, side="right").save(folder / "model.json")
    r = rec.register_session_folder("P0042", folder)
    assert r.new_visit and r.added == ["model.json"]
    assert rec.latest_model("P0042").visit == 1 and rec.visit_files("P0042", 1).keys() == {"model.json"}
    assert rec.check().ok
