"""Opening the record's database: where it is, its engine, its schema version, its errors.

* Where: ``--db URL`` (any SQLAlchemy URL; ``postgresql://`` uses psycopg 3), else
  ``$ANKLE_OCP_DB``, else the SQLite file ``record.sqlite`` in the host's state folder (the folder
  ``ankle-ocp home`` keeps the rigs' zeros in, :func:`ankle_ocp.state.state_dir`). A plain path means
  an SQLite file there.
* SQLite: WAL (readers never wait for a writer), ``busy_timeout``, foreign keys on, synchronous
  FULL, and every write transaction ``BEGIN IMMEDIATE`` so two writers queue instead of failing
  half-way. PostgreSQL: writers queue on one advisory lock. Both retry a transaction that lost a
  race (:func:`retrying`).
* Schema: Alembic migrations (``migrations/``). A new database gets the newest schema; an older one
  is migrated (an SQLite file is copied first, ``record.sqlite.schema-0001.bak``); a newer one (made
  by a later ankle-ocp) is refused with one line.
* Errors of the driver become one line (exit 2 for what the user can fix, 3 for a full disk).
"""
from __future__ import annotations

import errno
import os
import re
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

from sqlalchemy import create_engine, event, inspect, text
from sqlalchemy.engine import URL, Engine, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, IntegrityError, NoSuchModuleError, OperationalError

from ankle_ocp.app.record.schema import HEAD
from ankle_ocp.errors import AnkleOcpError, BadInput, RecordingFailed
from ankle_ocp.state import state_dir

DB_ENV = "ANKLE_OCP_DB"
STORE_ENV = "ANKLE_OCP_STORE"
DEFAULT_NAME = "record.sqlite"
#: every schema revision this version knows, oldest first (the migrations' ids)
REVISIONS = ("0001", "0002", "0003")
BUSY_TIMEOUT_S = 30.0
#: the advisory lock PostgreSQL writers queue on (any constant; "ankle" on a phone keypad)
PG_LOCK = 26553
MIGRATIONS = Path(__file__).with_name("migrations")
T = TypeVar("T")


@dataclass(frozen=True)
class Location:
    url: URL
    sqlite_file: Path | None          #: the database file (None for a server)
    store_root: Path
    shown: str                        #: the URL without a password, for messages


def locate(db: str | None = None, store: str | None = None) -> Location:
    """Where the record is (see the module docstring)."""
    given = db or os.environ.get(DB_ENV) or None
    where = "--db" if db else (DB_ENV if given else None)
    if given is None:
        path = state_dir() / DEFAULT_NAME
        url = URL.create("sqlite", database=str(path))
    elif "://" not in given:
        path = Path(given).expanduser()
        url = URL.create("sqlite", database=str(path))
    else:
        try:
            url = make_url(given)
        except ArgumentError:
            raise BadInput(f"not a database URL: {given!r} (e.g. postgresql://user@host:5432/clinic, or a "
                           "file path for SQLite)", where=where) from None
        if url.drivername in ("postgresql", "postgres"):
            url = url.set(drivername="postgresql+psycopg")
        if url.get_backend_name() == "sqlite":
            if not url.database or url.database == ":memory:":
                raise BadInput("an SQLite record needs a file (sqlite:////path/record.sqlite)", where=where)
            path = Path(url.database).expanduser()
        else:
            path = None
    if path is not None:
        root = Path(store) if store else path.parent / "store"
    else:
        env = store or os.environ.get(STORE_ENV)
        tag = re.sub(r"[^A-Za-z0-9._-]+", "_", f"{url.host or 'local'}-{url.port or ''}-{url.database or ''}")
        root = Path(env) if env else state_dir() / f"store-{tag}"
    return Location(url, path, root, url.render_as_string(hide_password=True))


def _sqlite_events(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _connect(dbapi, _record):                   # the driver's own transactions off: ours below
        dbapi.isolation_level = None
        cur = dbapi.cursor()
        cur.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        cur.execute("PRAGMA journal_mode = WAL")
        cur.execute("PRAGMA foreign_keys = ON")
        cur.execute("PRAGMA synchronous = FULL")
        cur.close()

    @event.listens_for(engine, "begin")
    def _begin(conn):
        conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get("write") else "BEGIN")


def _create_file(path: Path) -> None:
    """The database file and its folder, owner-only, before SQLite opens it (its -wal and -shm
    files take the database file's permissions)."""
    try:
        if not path.parent.is_dir():
            path.parent.mkdir(mode=0o700, parents=True)
        if not path.exists():
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            os.close(fd)
    except FileExistsError:
        pass
    except OSError as exc:
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise BadInput(f"cannot create the record's database here ({exc.strerror}: the folder is read-only or "
                           "not this user's)", file=str(path)) from None
        raise RecordingFailed(f"cannot create the record's database {path} ({exc.strerror or exc}); "
                              "nothing was recorded") from None


def make_engine(loc: Location) -> Engine:
    try:
        return _engine(loc)
    except (NoSuchModuleError, ImportError) as exc:
        raise BadInput(f"no database driver for {loc.url.drivername!r} here ({exc.__class__.__name__}); the record "
                       "speaks SQLite and PostgreSQL (postgresql://user@host:5432/db)", where=loc.shown) from None


def _engine(loc: Location) -> Engine:
    if loc.sqlite_file is not None:
        _create_file(loc.sqlite_file)
        engine = create_engine(loc.url, connect_args={"timeout": BUSY_TIMEOUT_S})
        _sqlite_events(engine)
        return engine
    if loc.url.get_backend_name() == "postgresql":
        return create_engine(loc.url, connect_args={"connect_timeout": 10})
    return create_engine(loc.url)


def explain(exc: BaseException, loc: Location) -> AnkleOcpError:
    """A driver's error as one line: what failed, where, what to do."""
    msg = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
    low = msg.lower()
    if loc.sqlite_file is not None:
        f = str(loc.sqlite_file)
        if "readonly" in low or "read-only" in low or _read_only(loc.sqlite_file):
            return BadInput("the record's database is read-only (its folder or file cannot be written; check "
                            "the permissions and the mount)", file=f)
        if "unable to open" in low:
            return BadInput("cannot open the record's database (does its folder exist and may this user write "
                            "it?)", file=f)
        if "disk is full" in low or "disk i/o" in low or "no space" in low:
            return RecordingFailed(f"cannot write the record's database {f} (database or disk is full); "
                                   "nothing of this command was recorded, every earlier record is kept")
        if "locked" in low or "busy" in low:
            return RecordingFailed(f"the record's database {f} stayed locked by another process for "
                                   f"{BUSY_TIMEOUT_S:g} s; nothing of this command was recorded")
        if "not a database" in low or "malformed" in low:
            return BadInput(f"not an SQLite database, or a damaged one ({msg})", file=f)
        return RecordingFailed(f"the record's database {f} failed: {msg}")
    if isinstance(exc, OperationalError) and ("connect" in low or "resolve" in low or "timeout" in low
                                              or "refused" in low or "translate host" in low):
        return BadInput(f"cannot reach the database server at host {loc.url.host or 'localhost'}, port "
                        f"{loc.url.port or 5432} ({msg})", where=loc.shown)
    if "no space" in low or "disk full" in low:
        return RecordingFailed(f"the database server is out of space ({msg}); nothing of this command was "
                               "recorded, every earlier record is kept")
    return RecordingFailed(f"the record's database {loc.shown} failed: {msg}")


def _read_only(path: Path) -> bool:
    """The database's folder (or the file) cannot be written: a read-only mount or permissions."""
    folder = path.parent
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return True
    except OSError:
        return False
    return not os.access(folder, os.W_OK) or (path.exists() and not os.access(path, os.W_OK))


def _transient(exc: BaseException) -> bool:
    """A transaction that lost a race with another process (worth running again)."""
    if isinstance(exc, IntegrityError):
        return True                                        # a number or chain link taken meanwhile
    msg = str(getattr(exc, "orig", exc)).lower()
    code = getattr(getattr(exc, "orig", None), "sqlstate", None)
    return "locked" in msg or "busy" in msg or code in ("40001", "40P01", "55P03")


def retrying(loc: Location, fn: Callable[[], T], attempts: int = 8) -> T:
    """Run the transaction ``fn``; again when it lost a race; a driver error as one line."""
    delay = 0.02
    for attempt in range(attempts):
        try:
            return fn()
        except (DBAPIError, sqlite3.Error) as exc:
            if attempt + 1 < attempts and _transient(exc):
                time.sleep(delay)
                delay = min(delay * 2, 1.0)
                continue
            raise explain(exc, loc) from None
    raise AssertionError("unreachable")


def schema_version(conn) -> str | None:
    """The database's Alembic revision; None for an empty database."""
    names = set(inspect(conn).get_table_names())
    if "alembic_version" not in names:
        if names:
            raise BadInput(f"not an ankle-ocp record (tables {', '.join(sorted(names))[:120]}, no schema version)")
        return None
    row = conn.execute(text("SELECT version_num FROM alembic_version")).first()
    return row[0] if row else None


def ensure_schema(engine: Engine, loc: Location) -> str | None:
    """Bring the database to :data:`~ankle_ocp.app.record.schema.HEAD`; return the revision it was
    migrated from (None: it was new or already current). A newer revision is refused."""
    with engine.connect() as conn:
        found = schema_version(conn)
    if found == HEAD:
        return None
    if found is not None and found not in REVISIONS:
        raise BadInput(f"the record was made by a newer ankle-ocp (schema revision {found}; this ankle-ocp "
                       f"knows up to {HEAD}): upgrade ankle-ocp to use it; nothing was changed", file=loc.shown)
    if found is not None and loc.sqlite_file is not None:
        _backup(loc.sqlite_file, found)
    from alembic import command  # local import: alembic is needed only to create or migrate a database
    from alembic.config import Config  # local import: alembic is needed only to create or migrate a database

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.connect().execution_options(write=True) as conn:
        with conn.begin():
            if conn.dialect.name == "postgresql":
                conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": PG_LOCK})
            now = schema_version(conn)                  # another process may have done it meanwhile
            if now != HEAD:
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, "head")
    return found


def _backup(path: Path, revision: str) -> None:
    """A copy of an SQLite record before it is migrated (owner-only), with SQLite's backup API."""
    target = path.with_name(f"{path.name}.schema-{revision}.bak")
    if target.exists():
        return
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.close(fd)
    src, dst = sqlite3.connect(path), sqlite3.connect(target)
    try:
        src.backup(dst)
    finally:
        src.close()
        dst.close()
