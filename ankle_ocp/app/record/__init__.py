"""The patient record: patients across visits, in SQLite by default or a clinic's PostgreSQL server.

SQLAlchemy 2 models (:mod:`.schema`) and Alembic migrations (``migrations/``), a content-addressed
file store beside the database (:mod:`.store`), the typed API (:mod:`.api`: :func:`open_record`,
:class:`Record` with ``add_patient``, ``register_session_folder``, ``guard_run``, ``latest_model``,
``current_rom``, ``visits``, ``check``, export and import) and the progress page (:mod:`.progress`).
Importing this package loads SQLAlchemy: commands import it inside the function that needs it.
"""
from ankle_ocp.app.record.api import (CheckReport, GuardResult, ModelRef, PatientInfo, Record, Registration, VisitRow,
                                      check_pid, open_record)
from ankle_ocp.app.record.db import DB_ENV, STORE_ENV, locate

__all__ = ["CheckReport", "DB_ENV", "GuardResult", "ModelRef", "PatientInfo", "Record", "Registration", "STORE_ENV",
           "VisitRow", "check_pid", "locate", "open_record"]
