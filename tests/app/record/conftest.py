"""The record's fixtures: a throw-away PostgreSQL server, a database URL per back-end, session folders.

The server is Debian's ``postgresql`` (``make test`` installs it when root): ``initdb`` into a
temporary folder, started on a free port of 127.0.0.1 (and a socket in that folder), stopped and
removed at the end of the test session. When it cannot be started the PostgreSQL cases are
skipped with the reason, never passed.
"""
from __future__ import annotations

import contextlib
import glob
import itertools
import os
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import pytest

_counter = itertools.count()


def _bindir() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    if found:
        return Path(found[-1]).parent
    exe = shutil.which("initdb")
    return Path(exe).parent if exe else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def postgres_server():
    """(host, port) of a new PostgreSQL server in a temporary folder, stopped and removed on the way
    out; a skip saying why when none can be started."""
    bindir = _bindir()
    if bindir is None:
        pytest.skip("PostgreSQL server programs not found (Debian: apt-get install postgresql; make test installs it as root)")
    base = Path(tempfile.mkdtemp(prefix="ankle-ocp-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:                           # initdb refuses to run as root
        if shutil.which("runuser") is None:
            pytest.skip("running as root without runuser: cannot start PostgreSQL as another user")
        try:
            shutil.chown(base, "postgres")
        except (LookupError, PermissionError) as exc:
            pytest.skip(f"no postgres user to run the server as ({exc})")
        as_user = ["runuser", "-u", "postgres", "--"]
    port = _free_port()
    data, log = base / "db", base / "log"
    init = subprocess.run(as_user + [str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres",
                                     "--no-sync", "-E", "UTF8"], capture_output=True, text=True)
    started = False
    try:
        if init.returncode != 0:
            pytest.skip(f"initdb failed: {init.stderr.strip().splitlines()[-1:]}")
        start = subprocess.run(as_user + [str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-t", "60",
                                          "-o", f"-k {base} -h 127.0.0.1 -p {port} -F", "start"],
                               capture_output=True, text=True)
        if start.returncode != 0:
            tail = log.read_text().strip().splitlines()[-1:] if log.exists() else start.stderr.strip().splitlines()[-1:]
            pytest.skip(f"the PostgreSQL server did not start: {tail}")
        started = True
        yield "127.0.0.1", port
    finally:
        if started:
            subprocess.run(as_user + [str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"],
                           capture_output=True)
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(scope="session")
def pg_server():
    """(host, port) of a PostgreSQL server of this test session, or a skip saying why there is none."""
    with postgres_server() as server:
        yield server


def new_pg_database(server) -> str:
    """A fresh, empty database on the test server; its URL."""
    import psycopg
    host, port = server
    name = f"t{os.getpid()}_{next(_counter)}"
    with psycopg.connect(host=host, port=port, user="postgres", dbname="postgres", autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"postgresql+psycopg://postgres@{host}:{port}/{name}"


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request):
    return request.param


@pytest.fixture
def db_url(backend, tmp_path, request):
    """A new, empty record database of each back-end (SQLite file; a database on the test server)."""
    if backend == "sqlite":
        return str(tmp_path / "state" / "record.sqlite")
    return new_pg_database(request.getfixturevalue("pg_server"))


@pytest.fixture
def rec(db_url, tmp_path):
    from ankle_ocp.app.record import open_record
    r = open_record(db_url, store=str(tmp_path / "state" / "store"))
    yield r
    r.close()


@pytest.fixture
def visit(rec, demo, tmp_path):
    """The demo's folder registered as visit 1 of DEMO-001 (left foot), ROM 20/50/35/15 in the record."""
    from ankle_ocp.rom import Rom
    rec.add_patient("DEMO-001", "left", rom=Rom(20, 50, 35, 15))
    v = make_visit(demo.folder.root, tmp_path / "v1", 1)
    rec.register_session_folder("DEMO-001", v)
    return v


def make_visit(demo_folder: Path, dest: Path, k: int, patient_id: str | None = None, unique_log: bool = False) -> Path:
    """A copy of the demo's session folder as visit ``k`` (its acquisitions differ by a comment line,
    so the record sees another visit; optionally the model's patient id rewritten, and the run log
    made unique too, so that the visit's bytes are not already in the store)."""
    import json
    dest.mkdir(parents=True)
    for f in Path(demo_folder).iterdir():
        if f.is_file():
            shutil.copy2(f, dest / f.name)
    for p in sorted(dest.glob("session_*.csv")) + ([dest / "run_log.csv"] if unique_log else []):
        p.write_text(f"# visit: {k}\n" + p.read_text())
    if patient_id is not None:
        for p in sorted(dest.glob("model*.json")):      # every stage's fit
            d = json.loads(p.read_text())
            d["patient_id"] = patient_id
            p.write_text(json.dumps(d, indent=1))
    return dest
