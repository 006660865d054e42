"""Reliability of the record (issue 29 item 4): concurrent writers lose nothing; a process killed at a
random point of a registration leaves the database consistent and no half file in the store; a
full disk is one line and keeps every earlier record; a read-only folder is one line."""
from __future__ import annotations

import errno
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from ankle_ocp.app.record import open_record
from ankle_ocp.app.record import store as store_mod
from ankle_ocp.errors import BadInput, RecordingFailed
from ankle_ocp.rom import Rom
from tests.app.record.conftest import make_visit

ROOT = Path(__file__).resolve().parents[3]
PID = "DEMO-001"
ENV = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1")


def _worker(url: str, store: Path, pid: str, folders) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tests.app.record.worker", url, str(store), pid, *map(str, folders)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)


def _visits(demo, tmp_path: Path, n: int, start: int = 1, tag: str = "v", unique_log: bool = False) -> list[Path]:
    return [make_visit(demo.folder.root, tmp_path / f"{tag}{k}", k, unique_log=unique_log) for k in range(start, start + n)]


@pytest.mark.slow
def test_two_processes_registering_at_once_lose_nothing(rec, db_url, demo, tmp_path):
    rec.add_patient(PID, "left", rom=Rom(20, 50, 35, 15))
    a, b = _visits(demo, tmp_path, 4, 1, "a"), _visits(demo, tmp_path, 4, 5, "b")
    procs = [_worker(db_url, rec.store.root, PID, fs) for fs in (a, b)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
        assert out.split().count("done") == 4
    rows = rec.visits(PID)
    assert sorted(v.number for v in rows) == list(range(1, 9))          # eight visits, numbered once each
    n = len(demo.folder.session_files())                                 # the demo's acquisitions
    assert all(v.model is not None and v.runs == 1 and v.acquisitions == n for v in rows)
    folders = {Path(v.folder).name for v in rows}
    assert folders == {f.name for f in a + b}
    c = rec.check()
    assert c.ok and c.audit_entries == 1 + 8 and c.unreferenced == 0


@pytest.mark.slow
def test_sigkill_at_random_points_of_a_registration_leaves_the_record_consistent(rec, db_url, demo, tmp_path, backend):
    """Each round starts a registering process and kills it (SIGKILL) at a random time between its
    ``ready`` and the time a whole registration takes; then `db check`, and the visit must be in
    the record whole or not at all. The counts of each outcome are printed."""
    rec.add_patient(PID, "left", rom=Rom(20, 50, 35, 15))
    t0 = time.monotonic()
    p = _worker(db_url, rec.store.root, PID, _visits(demo, tmp_path, 1, 100, "timing"))
    assert p.stdout.readline().strip() == "ready"
    ready = time.monotonic()
    assert p.stdout.readline().startswith("done")
    took = time.monotonic() - ready
    p.wait(timeout=60)
    assert took < 30, f"a registration took {took:.1f} s (startup {ready - t0:.1f} s)"
    rng = random.Random(29)
    counts = {"nothing": 0, "files only": 0, "whole visit": 0}
    rounds = 20
    for k in range(rounds):
        folder = make_visit(demo.folder.root, tmp_path / f"k{k}", k)
        files_before = set(rec.store.names())
        p = _worker(db_url, rec.store.root, PID, [folder])
        assert p.stdout.readline().strip() == "ready"
        time.sleep(rng.uniform(0.0, took * 1.1))
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=30)
        c = rec.check()                                                 # what `db check` does
        assert c.ok, c
        assert not any((rec.store.root / "tmp").iterdir())             # swept: no half file left anywhere
        assert c.bad == () and c.missing == ()
        mine = [v for v in rec.visits(PID) if v.folder and Path(v.folder).name == folder.name]
        if mine:
            v = mine[0]
            assert v.model is not None and v.acquisitions == len(demo.folder.session_files()) and v.runs == 1  # whole
            counts["whole visit"] += 1
        elif set(rec.store.names()) - files_before:
            counts["files only"] += 1
        else:
            counts["nothing"] += 1
        again = rec.register_session_folder(PID, folder)                # the clinician registers it again
        assert again.new_visit != bool(mine) and rec.check().ok
    print(f"\nSIGKILL rounds on {backend}: {counts} (registration {took * 1000:.0f} ms)")
    assert sum(counts.values()) == rounds
    assert len({v.number for v in rec.visits(PID)}) == 1 + rounds


def test_a_full_disk_while_storing_is_one_line_and_keeps_every_earlier_record(rec, demo, tmp_path, monkeypatch):
    rec.add_patient(PID, "left", rom=Rom(20, 50, 35, 15))
    v1, v2 = _visits(demo, tmp_path, 2, unique_log=True)
    rec.register_session_folder(PID, v1)
    real, room = store_mod.os_write, {"n": 100_000}

    def full(fd, data):                              # 100 kB left, less than the run log: what fits, then ENOSPC
        if room["n"] <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        k = real(fd, bytes(data[:room["n"]]))
        room["n"] -= k
        return k
    monkeypatch.setattr(store_mod, "os_write", full)
    with pytest.raises(RecordingFailed) as e:
        rec.register_session_folder(PID, v2)
    msg = str(e.value)
    assert "No space left on device" in msg and "every earlier record is kept" in msg and "\n" not in msg
    monkeypatch.setattr(store_mod, "os_write", real)
    assert [v.number for v in rec.visits(PID)] == [1]
    c = rec.check()
    assert c.ok and not any((rec.store.root / "tmp").iterdir())
    assert rec.register_session_folder(PID, v2).visit == 2              # room again: it goes in whole


def test_a_full_database_is_one_line_and_keeps_every_earlier_record(tmp_path, demo):
    """SQLite's own "database or disk is full" (its page limit reached, as on a full disk)."""
    rec = open_record(str(tmp_path / "state" / "record.sqlite"))
    rec.add_patient(PID, "left", rom=Rom(20, 50, 35, 15))
    v1, v2 = _visits(demo, tmp_path, 2)
    rec.register_session_folder(PID, v1)
    with rec.engine.connect() as conn:
        pages = conn.exec_driver_sql("PRAGMA page_count").scalar()
    rec.engine.dispose()

    @sa.event.listens_for(rec.engine, "connect")
    def _cap(dbapi, _):
        dbapi.execute(f"PRAGMA max_page_count = {pages}")
    with pytest.raises(RecordingFailed) as e:
        for k in range(200):
            rec.add_patient(f"P{k:04d}", "right", "x" * 1500)
    msg = str(e.value)
    assert "database or disk is full" in msg and "every earlier record is kept" in msg and "\n" not in msg
    n = len(rec.patients())
    rec.close()
    again = open_record(str(tmp_path / "state" / "record.sqlite"))
    assert len(again.patients()) == n and [v.number for v in again.visits(PID)] == [1]
    assert again.check().ok
    again.close()


def _namespace() -> list[str]:
    if shutil.which("unshare") is None:
        pytest.skip("util-linux unshare is not installed")
    ns = ["unshare", "--mount"] + ([] if os.geteuid() == 0 else ["--map-root-user"])
    probe = subprocess.run(ns + ["sh", "-c", "mount -t tmpfs -o size=4k tmpfs /mnt"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {probe.stderr.decode().strip()}")
    return ns


def _cli() -> str:
    return f"{sys.executable} -m ankle_ocp"


@pytest.mark.slow
def test_on_a_real_full_tmpfs_the_import_that_does_not_fit_is_one_line(tmp_path, demo):
    """The state folder on a tmpfs with room for the first visit and half of the next's own files
    (its sessions and run log; the rest is stored once) beside the database: visits are imported
    until one does not fit; that one fails with one line (exit 3) and `db check` finds every earlier
    visit whole."""
    from ankle_ocp.app.record.api import KEPT_FILES
    ns = _namespace()
    folders = _visits(demo, tmp_path, 4, unique_log=True)
    first = sum((folders[0] / n).stat().st_size for n in KEPT_FILES if (folders[0] / n).is_file())
    own = sum(p.stat().st_size for p in [*folders[0].glob("session_*.csv"), folders[0] / "run_log.csv"])
    size_k = (first + 3 * own // 2 + 400_000) // 1024
    disk, kept = tmp_path / "disk", tmp_path / "kept"
    disk.mkdir()
    kept.mkdir()
    script = (f'mount -t tmpfs -o size={size_k}k tmpfs {disk} || exit 99; export ANKLE_OCP_STATE_DIR={disk}; '
              f'{_cli()} patient add {PID} --side left --rom 20,50,35,15 || exit 98; '
              + "".join(f'{_cli()} db import {f} --patient {PID} > {kept}/out{k} 2> {kept}/err{k}; echo $? > {kept}/rc{k}; '
                        for k, f in enumerate(folders))
              + f'{_cli()} db check > {kept}/check 2>&1; echo $? > {kept}/check_rc; cp -a {disk}/. {kept}/state/')
    proc = subprocess.run(ns + ["sh", "-c", script], capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=600)
    assert proc.returncode not in (98, 99), proc.stderr
    rcs = [int((kept / f"rc{k}").read_text()) for k in range(len(folders))]
    ok = rcs.index(3) if 3 in rcs else len(rcs)
    assert 1 <= ok < len(rcs) and all(r == 0 for r in rcs[:ok]), rcs
    err = (kept / f"err{ok}").read_text()
    assert len(err.strip().splitlines()) == 1 and "No space left on device" in err and "Traceback" not in err, err
    assert "every earlier record is kept" in err
    assert int((kept / "check_rc").read_text()) == 0, (kept / "check").read_text()
    rec = open_record(str(kept / "state" / "record.sqlite"))
    assert [v.number for v in rec.visits(PID)] == list(range(1, ok + 1))
    assert all(v.runs == 1 for v in rec.visits(PID))
    rec.close()


@pytest.mark.slow
def test_a_read_only_record_folder_is_one_line_and_changes_nothing(tmp_path, demo):
    ns = _namespace()
    folder = _visits(demo, tmp_path, 1)[0]
    disk, kept = tmp_path / "disk", tmp_path / "kept"
    disk.mkdir()
    kept.mkdir()
    script = (f'mount -t tmpfs -o size=8m tmpfs {disk} || exit 99; export ANKLE_OCP_STATE_DIR={disk}; '
              f'{_cli()} patient add {PID} --side left || exit 98; mount -o remount,ro {disk} || exit 97; '
              f'{_cli()} db import {folder} --patient {PID} > {kept}/out 2> {kept}/err; echo $? > {kept}/rc; '
              f'{_cli()} patient add P0002 --side left 2> {kept}/err2; echo $? > {kept}/rc2; '
              f'cp -a {disk}/. {kept}/state/')
    proc = subprocess.run(ns + ["sh", "-c", script], capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=300)
    assert proc.returncode not in (97, 98, 99), proc.stderr
    for rc, err in (("rc", "err"), ("rc2", "err2")):
        text = (kept / err).read_text()
        assert int((kept / rc).read_text()) == 2, text
        assert len(text.strip().splitlines()) == 1 and "read-only" in text and "Traceback" not in text, text
    rec = open_record(str(kept / "state" / "record.sqlite"))
    assert [p.pid for p in rec.patients()] == [PID] and rec.visits(PID) == []
    rec.close()
