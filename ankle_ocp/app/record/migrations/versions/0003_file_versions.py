"""Files of a visit get versions: ``visit_files`` keyed by (visit, name, version) with the time each
was added, so that a file made again (a re-planned plan, a report made again, a second run's log)
is kept beside the earlier one instead of being refused. Every file of 0002 becomes version 1,
added when its visit was registered. Runs get ``started_at`` (the run log's ``started``): a
changed log with another start is another run of the visit, one with the same start an edit.

Revision ID: 0003
Revises: 0002
"""
from alembic import op
import sqlalchemy as sa

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

TZ = sa.DateTime(timezone=True)


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("started_at", TZ))
    with op.batch_alter_table("visit_files") as batch:
        batch.add_column(sa.Column("version", sa.Integer(), nullable=False, server_default="1"))
        batch.add_column(sa.Column("added_at", TZ))
    files = sa.table("visit_files", sa.column("visit_id", sa.Integer), sa.column("added_at", TZ))
    visits = sa.table("visits", sa.column("id", sa.Integer), sa.column("created_at", TZ))
    op.execute(files.update().values(added_at=sa.select(visits.c.created_at)
                                     .where(visits.c.id == files.c.visit_id).scalar_subquery()))
    with op.batch_alter_table("visit_files", recreate="always") as batch:
        batch.alter_column("version", existing_type=sa.Integer(), server_default=None, existing_nullable=False)
        batch.alter_column("added_at", existing_type=TZ, nullable=False)
        batch.drop_constraint("pk_visit_files", type_="primary")
        batch.create_primary_key("pk_visit_files", ["visit_id", "name", "version"])


def downgrade() -> None:
    """Back to one file per name: refused while any file has a later version (0002 cannot hold it)."""
    files = sa.table("visit_files", sa.column("version", sa.Integer))
    later = op.get_bind().execute(sa.select(sa.func.count()).select_from(files).where(files.c.version > 1)).scalar()
    if later:
        raise RuntimeError(f"{later} visit file(s) have later versions, which schema 0002 cannot hold: not downgraded")
    with op.batch_alter_table("visit_files", recreate="always") as batch:
        batch.drop_constraint("pk_visit_files", type_="primary")
        batch.create_primary_key("pk_visit_files", ["visit_id", "name"])
        batch.drop_column("added_at")
        batch.drop_column("version")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("started_at")
