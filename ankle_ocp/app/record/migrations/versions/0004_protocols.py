"""The patients' saved therapy protocols (``protocols``: patient, name, the PROTOCOL.toml's sha256
in the store, when saved; every version kept, the newest of a name in use).

Revision ID: 0004
Revises: 0003 (the versioned visit files)
"""
from alembic import op
import sqlalchemy as sa

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table("protocols",
                    sa.Column("id", sa.Integer(), nullable=False),
                    sa.Column("patient_id", sa.Integer(),
                              sa.ForeignKey("patients.id", name="fk_protocols_patient_id_patients"), nullable=False),
                    sa.Column("name", sa.String(40), nullable=False),
                    sa.Column("sha256", sa.String(64), sa.ForeignKey("files.sha256", name="fk_protocols_sha256_files"),
                              nullable=False),
                    sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
                    sa.PrimaryKeyConstraint("id", name="pk_protocols"))
    op.create_index("ix_protocols_patient_id", "protocols", ["patient_id"])


def downgrade() -> None:
    op.drop_table("protocols")
