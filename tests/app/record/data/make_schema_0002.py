"""Writes the fixture of the record's second schema (revision 0002): ``record-schema-0002.sqlite``, the
first schema's fixture migrated to 0002 by its own migration (``python -m tests.app.record.data.make_schema_0002``).
Its files are those of ``record-schema-0001-store``. Run once, when 0002 was the newest, and committed:
the upgrade test migrates these bytes to the newest schema."""
from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config

from ankle_ocp.app.record.db import MIGRATIONS

HERE = Path(__file__).parent


def main() -> None:
    db = HERE / "record-schema-0002.sqlite"
    shutil.copy(HERE / "record-schema-0001.sqlite", db)
    eng = sa.create_engine(f"sqlite:///{db}")
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with eng.begin() as c:
        cfg.attributes["connection"] = c
        command.upgrade(cfg, "0002")
    eng.dispose()
    with sqlite3.connect(db) as c:
        c.execute("PRAGMA journal_mode = DELETE")
        c.execute("VACUUM")
    print(f"wrote {db}")


if __name__ == "__main__":
    main()
