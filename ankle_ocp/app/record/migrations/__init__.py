"""Alembic migrations of the patient record (env.py; versions/ holds one file per schema revision)."""
