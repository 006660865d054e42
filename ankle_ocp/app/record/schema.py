"""The patient record's tables (SQLAlchemy 2 ORM), as the newest migration leaves them.

One row per thing that happened, each pointing at the stored bytes it came from (``files``, by
sha256; the bytes live in the content-addressed store, :mod:`ankle_ocp.app.record.store`):

    patients ─< visits ─< acquisitions, identifications, plans, runs     (each also keyed by patient)
    patients ─< roms (the ROM measured at intake or at a visit)
    visits ─< visit_files >─ files                  (every file of a session folder, every version of it)
    audit (append-only, hash-chained: what was done when, by whom)

The migrations under ``migrations/versions/`` create and change these tables; a test checks that
the migrated schema equals these models.
"""
from __future__ import annotations

import datetime as dt

from sqlalchemy import (BigInteger, Boolean, DateTime, Float, ForeignKey, Index, Integer, MetaData, String, Text,
                        UniqueConstraint)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

#: the Alembic revision these models describe (the newest migration)
HEAD = "0003"
SHA = String(64)           #: a sha256 in hex
HASH = String(71)          #: ``sha256:<hex>`` (model_hash, plan_samples_hash)


#: constraint names fixed, so that migrations name them the same on SQLite and PostgreSQL
NAMING = {"ix": "ix_%(column_0_label)s", "uq": "uq_%(table_name)s_%(column_0_name)s",
          "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s", "pk": "pk_%(table_name)s"}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


class Patient(Base):
    __tablename__ = "patients"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    pid: Mapped[str] = mapped_column(String(32), unique=True)          #: the pseudonymous id
    side: Mapped[str] = mapped_column(String(5))
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


class Visit(Base):
    __tablename__ = "visits"
    __table_args__ = (UniqueConstraint("patient_id", "number", name="uq_visit_number"),
                      UniqueConstraint("patient_id", "digest", name="uq_visit_digest"))
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), index=True)
    number: Mapped[int] = mapped_column(Integer)                      #: 1, 2, ... per patient
    date: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))   #: when the visit took place
    folder: Mapped[str | None] = mapped_column(Text)                  #: where the folder was when registered
    digest: Mapped[str] = mapped_column(SHA)                          #: sha256 of its acquisition files
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


class StoredFile(Base):
    __tablename__ = "files"
    sha256: Mapped[str] = mapped_column(SHA, primary_key=True)
    size: Mapped[int] = mapped_column(BigInteger)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


class VisitFile(Base):
    """A file of a visit by its name in the session folder; a file made again (a plan re-planned, a
    report made again, a second run's log) is the next ``version`` of that name, the earlier kept."""

    __tablename__ = "visit_files"
    visit_id: Mapped[int] = mapped_column(ForeignKey("visits.id"), primary_key=True)
    name: Mapped[str] = mapped_column(String(255), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True)     #: 1, 2, ... per name; the latest is the visit's
    sha256: Mapped[str] = mapped_column(ForeignKey("files.sha256"), index=True)
    added_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


class RomMeasure(Base):
    __tablename__ = "roms"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"))
    visit_id: Mapped[int | None] = mapped_column(ForeignKey("visits.id"))
    df: Mapped[float] = mapped_column(Float)
    pf: Mapped[float] = mapped_column(Float)
    inv: Mapped[float] = mapped_column(Float)
    ev: Mapped[float] = mapped_column(Float)
    measured_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
    source: Mapped[str] = mapped_column(String(32))                   #: intake, visit, import


class Acquisition(Base):
    __tablename__ = "acquisitions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), index=True)
    visit_id: Mapped[int] = mapped_column(ForeignKey("visits.id"), index=True)
    session_sha256: Mapped[str] = mapped_column(ForeignKey("files.sha256"))
    name: Mapped[str] = mapped_column(String(255))
    n_samples: Mapped[int] = mapped_column(Integer)
    outcome: Mapped[str] = mapped_column(String(16))                  #: complete, cut off
    stop_reason: Mapped[str | None] = mapped_column(Text)
    closest_what: Mapped[str | None] = mapped_column(String(16))
    closest_value_deg: Mapped[float | None] = mapped_column(Float)
    closest_past_deg: Mapped[float | None] = mapped_column(Float)     #: < 0 inside the ROM
    closest_margin_deg: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


class Identification(Base):
    __tablename__ = "identifications"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), index=True)
    visit_id: Mapped[int] = mapped_column(ForeignKey("visits.id"), index=True)
    model_sha256: Mapped[str] = mapped_column(ForeignKey("files.sha256"))
    name: Mapped[str] = mapped_column(String(255))
    model_hash: Mapped[str] = mapped_column(HASH, index=True)
    side: Mapped[str] = mapped_column(String(5))
    ttj_theta_z_deg: Mapped[float] = mapped_column(Float)
    ttj_theta_y_deg: Mapped[float] = mapped_column(Float)
    stj_phi_z_deg: Mapped[float] = mapped_column(Float)
    stj_phi_y_deg: Mapped[float] = mapped_column(Float)
    ttj_ci95_deg: Mapped[float | None] = mapped_column(Float)
    stj_ci95_deg: Mapped[float | None] = mapped_column(Float)
    covariance_json: Mapped[str | None] = mapped_column(Text)         #: 4x4 deg^2 of the four angles
    n_samples: Mapped[int | None] = mapped_column(Integer)
    accepted: Mapped[bool] = mapped_column(Boolean)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


class PlanRecord(Base):
    __tablename__ = "plans"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), index=True)
    visit_id: Mapped[int] = mapped_column(ForeignKey("visits.id"), index=True)
    plan_sha256: Mapped[str] = mapped_column(ForeignKey("files.sha256"))
    summary_sha256: Mapped[str] = mapped_column(ForeignKey("files.sha256"))
    protocol_sha256: Mapped[str | None] = mapped_column(ForeignKey("files.sha256"))
    plan_hash: Mapped[str] = mapped_column(HASH, index=True)          #: samples hash, computed from the CSV
    model_hash: Mapped[str] = mapped_column(HASH)
    rom_df: Mapped[float] = mapped_column(Float)
    rom_pf: Mapped[float] = mapped_column(Float)
    rom_inv: Mapped[float] = mapped_column(Float)
    rom_ev: Mapped[float] = mapped_column(Float)
    duration_s: Mapped[float] = mapped_column(Float)
    reps: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


class RunRecord(Base):
    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), index=True)
    visit_id: Mapped[int] = mapped_column(ForeignKey("visits.id"), index=True)
    plan_id: Mapped[int | None] = mapped_column(ForeignKey("plans.id"))
    log_sha256: Mapped[str] = mapped_column(ForeignKey("files.sha256"))
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))   #: the log's ``started``
    outcome: Mapped[str] = mapped_column(String(16))                  #: completed, stopped, cut off
    stop_reason: Mapped[str | None] = mapped_column(Text)
    reps_done: Mapped[int] = mapped_column(Integer)
    exercise_s: Mapped[float] = mapped_column(Float)                  #: time in the plan's motion
    rms_tracking_deg: Mapped[float | None] = mapped_column(Float)
    peak_tracking_deg: Mapped[float | None] = mapped_column(Float)
    closest_what: Mapped[str | None] = mapped_column(String(16))
    closest_value_deg: Mapped[float | None] = mapped_column(Float)
    closest_past_deg: Mapped[float | None] = mapped_column(Float)
    closest_margin_deg: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


class Audit(Base):
    __tablename__ = "audit"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
    actor: Mapped[str] = mapped_column(String(128))
    action: Mapped[str] = mapped_column(String(32))
    patient: Mapped[str | None] = mapped_column(String(32), index=True)
    detail: Mapped[str] = mapped_column(Text)                         #: JSON
    prev_hash: Mapped[str] = mapped_column(SHA, unique=True)          #: the chain: no two rows after one
    hash: Mapped[str] = mapped_column(SHA)


Index("ix_roms_patient_time", RomMeasure.patient_id, RomMeasure.measured_at)
