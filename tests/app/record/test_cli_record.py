"""The record's commands: patient add|list|show|rom, db import|export|check, progress (one line and
exit 2 for bad input, never a traceback), and that the other commands do not load SQLAlchemy."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ankle_ocp.app.record.schema import HEAD
from tests.app.record.conftest import make_visit
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def db(db_url, monkeypatch, tmp_path):
    monkeypatch.setenv("ANKLE_OCP_STORE", str(tmp_path / "state" / "store"))
    return ["--db", db_url]


def _one_line(rc, err, code=2):
    """Exit ``code`` and one line of message (argparse's usage lines before it aside), no traceback."""
    said = [ln for ln in err.strip().splitlines() if not ln.startswith(("usage:", " "))]
    assert rc == code and len(said) == 1 and "Traceback" not in err, err


def test_a_clinics_day_through_the_commands(db, demo, tmp_path, capsys):
    rc, out, err = run_cli(["patient", "add", "DEMO-001", "--side", "left", *db], capsys)
    assert rc == 0 and "added patient DEMO-001 (left foot), ROM - deg" in out, err
    v1 = make_visit(demo.folder.root, tmp_path / "v1", 1)
    rc, out, err = run_cli(["db", "import", v1, "--rom", "16,32,21,11", "--date", "2026-11-02", *db], capsys)
    assert rc == 0 and "new visit 1: registered" in out, err
    rc, out, err = run_cli(["db", "import", v1, *db], capsys)                  # again: said, not doubled
    assert rc == 0 and "already registered as visit 1" in out and "nothing added" in out
    v2 = make_visit(demo.folder.root, tmp_path / "v2", 2)
    rc, out, err = run_cli(["db", "import", v2, "--patient", "DEMO-001", "--date", "2026-11-09", *db], capsys)
    assert rc == 0 and "new visit 2" in out
    rc, out, err = run_cli(["patient", "rom", "DEMO-001", "18,35,22,12", "--visit", "2", *db], capsys)
    assert rc == 0 and "current ROM DF 18 / PF 35 / INV 22 / EV 12 deg" in out, out + err
    rc, out, err = run_cli(["patient", "list", *db], capsys)
    assert rc == 0 and "DEMO-001" in out and "2  DF 18" in out
    rc, out, err = run_cli(["patient", "show", "DEMO-001", *db], capsys)
    assert rc == 0, err
    lines = out.splitlines()
    assert "current ROM: DF 18 / PF 35 / INV 22 / EV 12 deg" in out and "latest accepted model: visit 2" in out
    rows = [ln for ln in lines if ln.strip().startswith(("1 2026-11-02", "2 2026-11-09"))]
    assert len(rows) == 2 and "16/32/21/11" in rows[0] and "18/35/22/12" in rows[1] and "completed" in rows[1]
    page = tmp_path / "progress.html"
    rc, out, err = run_cli(["progress", "DEMO-001", "--out", page, *db], capsys)
    assert rc == 0 and page.is_file(), err
    html = page.read_text()
    assert html.count("data:image/svg+xml;base64,") == 1 and "<script" not in html and "http" not in html.split("<style>")[0]
    assert "DEMO-001" in html and "16/32/21/11" in html
    rc, out, err = run_cli(["progress", "DEMO-001", "--out", page, *db], capsys)
    _one_line(rc, err)                                                       # no overwrite without --force
    out_tar = tmp_path / "DEMO-001.tar.gz"
    rc, out, err = run_cli(["db", "export", "DEMO-001", "--out", out_tar, *db], capsys)
    assert rc == 0 and "2 visit(s)" in out, err
    rc, out, err = run_cli(["db", "import", out_tar, "--db", str(tmp_path / "colleague" / "record.sqlite")], capsys)
    assert rc == 0 and out.count("new visit") == 2, err
    rc, out, err = run_cli(["db", "check", *db], capsys)
    assert rc == 0 and "record ok" in out and f"schema revision {HEAD}" in out and "chain unbroken" in out, out + err


def test_bad_input_is_one_line(db, demo, tmp_path, capsys):
    for args, words in ((["patient", "add", "JaneDoe", "--side", "left"], "looks like a name"),
                        (["patient", "add", "P1/2", "--side", "left"], "path separator"),
                        (["patient", "add", "P0001", "--side", "left", "--rom", "20,50,35"], "four comma-separated"),
                        (["patient", "show", "P0404"], "no patient 'P0404'"),
                        (["progress", "P0404", "--out", tmp_path / "p.html"], "no patient 'P0404'"),
                        (["db", "import", tmp_path / "nowhere"], "no such folder or archive"),
                        (["db", "import", tmp_path], "no patient given"),
                        (["db", "export", "P0404", "--out", tmp_path / "x.tar.gz"], "no patient 'P0404'"),
                        (["db", "export", "P0404", "--out", tmp_path / "x.zip"], "expected a name ending in .tar.gz")):
        rc, out, err = run_cli([*args, *db], capsys)
        _one_line(rc, err)
        assert words in err, (args, err)
    run_cli(["patient", "add", "P0001", "--side", "right", *db], capsys)
    rc, out, err = run_cli(["patient", "add", "P0001", "--side", "right", *db], capsys)
    _one_line(rc, err)
    assert "already in the record" in err
    v = make_visit(demo.folder.root, tmp_path / "v", 1)
    rc, out, err = run_cli(["db", "import", v, "--patient", "P0001", *db], capsys)     # a left foot's folder
    _one_line(rc, err)
    assert "is recorded with the right foot" in err
    rc, out, err = run_cli(["patient", "show", "P0001", *db], capsys)
    assert rc == 0 and "no visits yet" in out                                   # nothing recorded half


def test_an_unreachable_server_through_the_command_line(capsys):
    rc, out, err = run_cli(["patient", "list", "--db", "postgresql://clinic@127.0.0.1:9/record"], capsys)
    _one_line(rc, err)
    assert "host 127.0.0.1, port 9" in err


def test_commands_without_the_record_do_not_load_sqlalchemy():
    code = ("import sys; from ankle_ocp.app.cli import build_parser; build_parser(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('sqlalchemy', 'alembic', 'psycopg')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True).stdout
    assert out.strip() == "[]"


def test_a_command_imports_only_its_own_module(db, tmp_path):
    """cli.COMMANDS says which module registers which commands (each registers exactly those, in
    --help order); running 'progress' or 'patient show' loads neither the pipeline, nor the rig's
    code, nor the planner's solvers, nor rich (their start is Python, SQLAlchemy and what they draw)."""
    from ankle_ocp.app.cli import COMMANDS, NAMES, build_parser
    from ankle_ocp.app.reference import _subcommands
    assert [name for name, _ in _subcommands(build_parser())] == list(NAMES)
    for module, register, names in COMMANDS:
        assert [name for name, _ in _subcommands(build_parser(names[0]))] == list(names), module
    code = ("import sys; from ankle_ocp.app.cli import main; rc = main(sys.argv[1:]); "
            "print(rc, sorted({m.split('.')[0] if m.split('.')[0] != 'ankle_ocp' else '.'.join(m.split('.')[:3]) "
            "for m in sys.modules}))")
    env = dict(os.environ, ANKLE_OCP_STORE=str(tmp_path / "state" / "store"))
    run = lambda *args: subprocess.run([sys.executable, "-c", code, *map(str, args), *db], capture_output=True,  # noqa: E731
                                       text=True, cwd=ROOT, env=env, check=True).stdout.strip().splitlines()[-1]
    run("patient", "add", "P0001", "--side", "left")
    for args in (["patient", "show", "P0001"], ["progress", "P0001", "--out", tmp_path / "p.html"]):
        rc, loaded = run(*args).split(" ", 1)
        assert rc == "0" and "'sqlalchemy'" in loaded, loaded
        for heavy in ("ankle_ocp.app.pipeline", "hil", "toppra", "ruckig", "pinocchio", "rich",
                      "dask", "identification", "scipy", "alembic"):
            assert f"'{heavy}'" not in loaded, (args, heavy)
    out = subprocess.run([sys.executable, "-m", "ankle_ocp", "--version"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.startswith("ankle-ocp ")


def test_db_check_finds_a_damaged_file_and_a_forged_audit(db, db_url, demo, tmp_path, capsys, backend):
    run_cli(["patient", "add", "DEMO-001", "--side", "left", *db], capsys)
    v = make_visit(demo.folder.root, tmp_path / "v", 1)
    assert run_cli(["db", "import", v, *db], capsys)[0] == 0
    from ankle_ocp.app.record import open_record
    rec = open_record(db_url)
    victim = rec.visits("DEMO-001")[0].model.sha256
    path = rec.store.path(victim)
    path.chmod(0o600)
    path.write_bytes(path.read_bytes().replace(b"theta", b"THETA", 1))   # a stored model altered on disk
    rc, out, err = run_cli(["db", "check", *db], capsys)
    _one_line(rc, err, code=3)
    assert f"1 damaged file(s) ({victim[:12]}" in err and "1 do not" in out
    path.write_bytes(path.read_bytes().replace(b"THETA", b"theta", 1))
    assert run_cli(["db", "check", *db], capsys)[0] == 0
    with rec.engine.begin() as conn:                                       # an entry added past the chain
        conn.exec_driver_sql("INSERT INTO audit (at, actor, action, patient, detail, prev_hash, hash) VALUES "
                             "('2026-01-01 00:00:00', 'x@y', 'register', 'DEMO-001', '{}', 'forged', 'forged')")
    rc, out, err = run_cli(["db", "check", *db], capsys)
    _one_line(rc, err, code=3)
    assert "the audit chain broken at entry" in err
    rec.close()
