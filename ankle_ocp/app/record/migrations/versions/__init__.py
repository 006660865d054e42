"""The schema revisions of the patient record, oldest first (0001 the first schema)."""
