"""The audit's hash chain: each entry's hash covers the previous entry's hash and its own content,
so an entry removed, changed or inserted afterwards breaks every hash after it (``db check``).

The serialisation is part of the record's format (migration 0002 uses it to chain entries written
under the first schema): change it only with a migration that rehashes.
"""
from __future__ import annotations

import datetime as dt
import hashlib
import json

#: the ``prev_hash`` of the first entry
GENESIS = "0" * 64


def utc_text(at: dt.datetime) -> str:
    """An instant as UTC text with microseconds; a naive datetime (SQLite gives them back) is UTC."""
    if at.tzinfo is not None:
        at = at.astimezone(dt.timezone.utc).replace(tzinfo=None)
    return at.isoformat(timespec="microseconds")


def chain_hash(prev_hash: str, at: dt.datetime, actor: str, action: str, patient: str | None, detail: str) -> str:
    text = json.dumps([prev_hash, utc_text(at), actor, action, patient, detail], separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
