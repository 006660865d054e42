"""Alembic's environment for the patient record: always run on the connection the record opened
(``config.attributes["connection"]``), in one transaction, against the models' metadata."""
from __future__ import annotations

from alembic import context

from ankle_ocp.app.record.schema import Base

connection = context.config.attributes["connection"]
context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True,
                  transaction_per_migration=False)
with context.begin_transaction():
    context.run_migrations()
