"""The first schema of the patient record: patients, visits, stored files, ROMs, acquisitions,
identifications, plans, runs and the audit.

Revision ID: 0001
"""
from alembic import op
import sqlalchemy as sa

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

TZ = sa.DateTime(timezone=True)


def _closest() -> list[sa.Column]:
    return [sa.Column("closest_what", sa.String(16)), sa.Column("closest_value_deg", sa.Float()),
            sa.Column("closest_past_deg", sa.Float()), sa.Column("closest_margin_deg", sa.Float())]


def _owned(table: str) -> list:
    """patient_id and visit_id columns with their foreign keys and indexes' columns."""
    return [sa.Column("patient_id", sa.Integer(), sa.ForeignKey("patients.id", name=f"fk_{table}_patient_id_patients"),
                      nullable=False),
            sa.Column("visit_id", sa.Integer(), sa.ForeignKey("visits.id", name=f"fk_{table}_visit_id_visits"),
                      nullable=False)]


def _file(table: str, column: str, nullable: bool = False) -> sa.Column:
    return sa.Column(column, sa.String(64), sa.ForeignKey("files.sha256", name=f"fk_{table}_{column}_files"),
                     nullable=nullable)


def upgrade() -> None:
    op.create_table("patients",
                    sa.Column("id", sa.Integer(), nullable=False),
                    sa.Column("pid", sa.String(32), nullable=False),
                    sa.Column("side", sa.String(5), nullable=False),
                    sa.Column("notes", sa.Text(), nullable=False),
                    sa.Column("created_at", TZ, nullable=False),
                    sa.PrimaryKeyConstraint("id", name="pk_patients"),
                    sa.UniqueConstraint("pid", name="uq_patients_pid"))
    op.create_table("visits",
                    sa.Column("id", sa.Integer(), nullable=False),
                    sa.Column("patient_id", sa.Integer(), sa.ForeignKey("patients.id", name="fk_visits_patient_id_patients"),
                              nullable=False),
                    sa.Column("number", sa.Integer(), nullable=False),
                    sa.Column("date", TZ, nullable=False),
                    sa.Column("folder", sa.Text()),
                    sa.Column("digest", sa.String(64), nullable=False),
                    sa.Column("created_at", TZ, nullable=False),
                    sa.PrimaryKeyConstraint("id", name="pk_visits"),
                    sa.UniqueConstraint("patient_id", "number", name="uq_visit_number"),
                    sa.UniqueConstraint("patient_id", "digest", name="uq_visit_digest"))
    op.create_index("ix_visits_patient_id", "visits", ["patient_id"])
    op.create_table("files",
                    sa.Column("sha256", sa.String(64), nullable=False),
                    sa.Column("size", sa.BigInteger(), nullable=False),
                    sa.Column("created_at", TZ, nullable=False),
                    sa.PrimaryKeyConstraint("sha256", name="pk_files"))
    op.create_table("visit_files",
                    sa.Column("visit_id", sa.Integer(), sa.ForeignKey("visits.id", name="fk_visit_files_visit_id_visits"),
                              nullable=False),
                    sa.Column("name", sa.String(255), nullable=False),
                    _file("visit_files", "sha256"),
                    sa.PrimaryKeyConstraint("visit_id", "name", name="pk_visit_files"))
    op.create_index("ix_visit_files_sha256", "visit_files", ["sha256"])
    op.create_table("roms",
                    sa.Column("id", sa.Integer(), nullable=False),
                    sa.Column("patient_id", sa.Integer(), sa.ForeignKey("patients.id", name="fk_roms_patient_id_patients"),
                              nullable=False),
                    sa.Column("visit_id", sa.Integer(), sa.ForeignKey("visits.id", name="fk_roms_visit_id_visits")),
                    *(sa.Column(k, sa.Float(), nullable=False) for k in ("df", "pf", "inv", "ev")),
                    sa.Column("measured_at", TZ, nullable=False),
                    sa.Column("source", sa.String(32), nullable=False),
                    sa.PrimaryKeyConstraint("id", name="pk_roms"))
    op.create_index("ix_roms_patient_time", "roms", ["patient_id", "measured_at"])
    op.create_table("acquisitions",
                    sa.Column("id", sa.Integer(), nullable=False), *_owned("acquisitions"),
                    _file("acquisitions", "session_sha256"),
                    sa.Column("name", sa.String(255), nullable=False),
                    sa.Column("n_samples", sa.Integer(), nullable=False),
                    sa.Column("outcome", sa.String(16), nullable=False),
                    sa.Column("stop_reason", sa.Text()), *_closest(),
                    sa.Column("created_at", TZ, nullable=False),
                    sa.PrimaryKeyConstraint("id", name="pk_acquisitions"))
    op.create_table("identifications",
                    sa.Column("id", sa.Integer(), nullable=False), *_owned("identifications"),
                    _file("identifications", "model_sha256"),
                    sa.Column("name", sa.String(255), nullable=False),
                    sa.Column("model_hash", sa.String(71), nullable=False),
                    sa.Column("side", sa.String(5), nullable=False),
                    *(sa.Column(k, sa.Float(), nullable=False)
                      for k in ("ttj_theta_z_deg", "ttj_theta_y_deg", "stj_phi_z_deg", "stj_phi_y_deg")),
                    sa.Column("ttj_ci95_deg", sa.Float()), sa.Column("stj_ci95_deg", sa.Float()),
                    sa.Column("covariance_json", sa.Text()),
                    sa.Column("n_samples", sa.Integer()),
                    sa.Column("accepted", sa.Boolean(), nullable=False),
                    sa.Column("created_at", TZ, nullable=False),
                    sa.PrimaryKeyConstraint("id", name="pk_identifications"))
    op.create_index("ix_identifications_model_hash", "identifications", ["model_hash"])
    op.create_table("plans",
                    sa.Column("id", sa.Integer(), nullable=False), *_owned("plans"),
                    _file("plans", "plan_sha256"), _file("plans", "summary_sha256"),
                    _file("plans", "protocol_sha256", nullable=True),
                    sa.Column("plan_hash", sa.String(71), nullable=False),
                    sa.Column("model_hash", sa.String(71), nullable=False),
                    *(sa.Column(f"rom_{k}", sa.Float(), nullable=False) for k in ("df", "pf", "inv", "ev")),
                    sa.Column("duration_s", sa.Float(), nullable=False),
                    sa.Column("reps", sa.Integer(), nullable=False),
                    sa.Column("created_at", TZ, nullable=False),
                    sa.PrimaryKeyConstraint("id", name="pk_plans"))
    op.create_index("ix_plans_plan_hash", "plans", ["plan_hash"])
    op.create_table("runs",
                    sa.Column("id", sa.Integer(), nullable=False), *_owned("runs"),
                    sa.Column("plan_id", sa.Integer(), sa.ForeignKey("plans.id", name="fk_runs_plan_id_plans")),
                    _file("runs", "log_sha256"),
                    sa.Column("outcome", sa.String(16), nullable=False),
                    sa.Column("stop_reason", sa.Text()),
                    sa.Column("reps_done", sa.Integer(), nullable=False),
                    sa.Column("exercise_s", sa.Float(), nullable=False),
                    sa.Column("rms_tracking_deg", sa.Float()), sa.Column("peak_tracking_deg", sa.Float()),
                    *_closest(),
                    sa.Column("created_at", TZ, nullable=False),
                    sa.PrimaryKeyConstraint("id", name="pk_runs"))
    for table in ("acquisitions", "identifications", "plans", "runs"):
        op.create_index(f"ix_{table}_patient_id", table, ["patient_id"])
        op.create_index(f"ix_{table}_visit_id", table, ["visit_id"])
    op.create_table("audit",
                    sa.Column("id", sa.Integer(), nullable=False),
                    sa.Column("at", TZ, nullable=False),
                    sa.Column("actor", sa.String(128), nullable=False),
                    sa.Column("action", sa.String(32), nullable=False),
                    sa.Column("patient", sa.String(32)),
                    sa.Column("detail", sa.Text(), nullable=False),
                    sa.PrimaryKeyConstraint("id", name="pk_audit"))
    op.create_index("ix_audit_patient", "audit", ["patient"])


def downgrade() -> None:
    for table in ("audit", "runs", "plans", "identifications", "acquisitions", "roms", "visit_files", "files",
                  "visits", "patients"):
        op.drop_table(table)
