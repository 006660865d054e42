"""``db export`` / ``db import`` of one patient: a tar.gz a colleague's record can import.

Members: ``ankle-ocp-patient.json`` (format, the exporting schema revision, the patient, its visits
with their files by name and sha256 and every version of each with when it was added, its ROMs) and ``files/<sha256>`` for every file. Reading
takes only those members, by name (nothing is extracted to a path the archive chooses), and
checks every file's bytes against its sha256 before anything is registered.
"""
from __future__ import annotations

import io
import json
import os
import tarfile
import tempfile
from pathlib import Path

from ankle_ocp.app.record.api import Record, Registration
from ankle_ocp.app.record.store import HEX, sha256_bytes
from ankle_ocp.errors import BadInput

FORMAT = "ankle-ocp patient export 1"
INDEX = "ankle-ocp-patient.json"


def is_archive(path: Path) -> bool:
    return path.is_file() and tarfile.is_tarfile(path)


def write_archive(rec: Record, pid: str, out: Path) -> tuple[int, int]:
    """Write ``pid``'s export to ``out`` (atomically); return (visits, files)."""
    data, blobs = rec.export_patient(pid)
    index = json.dumps({"format": FORMAT, "schema": rec.revision(), **data}, indent=1, sort_keys=True).encode()
    fd, tmp = tempfile.mkstemp(prefix=out.name, suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        with tarfile.open(tmp, "w:gz") as tar:
            for name, payload in [(INDEX, index)] + [(f"files/{sha}", b) for sha, b in sorted(blobs.items())]:
                info = tarfile.TarInfo(name)
                info.size, info.mode = len(payload), 0o600
                tar.addfile(info, io.BytesIO(payload))
        os.chmod(tmp, 0o600)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return len(data["visits"]), len(blobs)


def import_archive(rec: Record, path: Path) -> list[Registration]:
    """Register the patient of the export ``path`` (see the module docstring)."""
    try:
        tar = tarfile.open(path, "r:*")
    except (tarfile.TarError, OSError) as exc:
        raise BadInput(f"not a readable archive ({exc})", file=str(path)) from None
    with tar:
        try:
            member = tar.getmember(INDEX)
            data = json.loads(tar.extractfile(member).read())
        except (KeyError, AttributeError, json.JSONDecodeError, UnicodeDecodeError):
            raise BadInput(f"not an ankle-ocp patient export (no readable {INDEX})", file=str(path)) from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise BadInput(f"expected format {FORMAT!r}, got {data.get('format') if isinstance(data, dict) else data!r}",
                           file=str(path), where=INDEX)
        blobs: dict[str, bytes] = {}
        for v in data.get("visits", []):
            entries = [(f.get("name"), f.get("sha256")) for f in v.get("versions") or [] if isinstance(f, dict)]
            for name, sha in list(v.get("files", {}).items()) + entries:
                if not HEX.match(str(sha)) or "/" in name or "\\" in name or name in (".", ".."):
                    raise BadInput(f"visit {v.get('number')}: bad file entry {name!r}", file=str(path), where=INDEX)
                if sha not in blobs:
                    try:
                        blobs[sha] = tar.extractfile(tar.getmember(f"files/{sha}")).read()
                    except (KeyError, AttributeError):
                        raise BadInput(f"visit {v.get('number')}: {name} (files/{sha[:12]}...) is missing",
                                       file=str(path)) from None
                    if sha256_bytes(blobs[sha]) != sha:
                        raise BadInput(f"visit {v.get('number')}: {name}: its bytes do not match its sha256 (a damaged "
                                       "or edited archive): nothing imported", file=str(path))
    with tempfile.TemporaryDirectory(prefix="ankle-ocp-import-") as tmp:
        steps = iter(range(1 << 30))

        def folder_of(v: dict, files: dict[str, str]) -> Path:
            d = Path(tmp) / f"visit-{int(v['number']):04d}-{next(steps)}"
            d.mkdir()
            for name, sha in files.items():
                (d / name).write_bytes(blobs[sha])
            return d
        try:
            return rec.import_patient(data, folder_of)
        except (KeyError, TypeError, ValueError) as exc:
            raise BadInput(f"malformed export ({exc.__class__.__name__}: {exc})", file=str(path), where=INDEX) from None
