"""The rom assessment JSON (``ankle-ocp rom`` → the clinician's acceptance → ``plan --rom-from``):
the one writer and the one reader.

The patient's passive range of motion as the rig measured it (:mod:`hil.rom_assess`), about the
axes of a model, one direction at a time::

    {"format": "ankle-ocp rom assessment", "version": 1,
     "measured_on": "2026-05-04", "model": "model.json", "model_hash": "sha256:...", "side": "left",
     "rig_id": "serial:/dev/ttyACM0", "speed_dps": 2.0, "margin_a": 0.1, "current_limit_a": [0.8, 0.8],
     "directions": {"df": {"rom_deg": 20.3, "reached_deg": 20.6, "cap_deg": 35.0,
                           "stopped_by": "resistance", "free_current_a": [0.20, 0.05],
                           "current_at_onset_a": [0.31, 0.06]}, "pf": {...}, "inv": {...}, "ev": {...}},
     "rom_deg": {"df": 20.3, "pf": null, "inv": 30.1, "ev": 15.5},
     "accepted": null}

``rom_deg`` is null in a direction where no resistance was found up to its cap (``stopped_by``
says what ended it: ``cap``, the rig range). ``accepted`` stays null until a clinician accepts the
measurement (``ankle-ocp rom --accept FILE``): then ``{"by": ..., "on": ..., "rom_deg": {...}}``,
the ROM accepted (the measured angles; a direction without one keeps the protocol's). Only an
accepted assessment is used as a protocol's ROM. A patient record (issue 29) can register this
file as it is.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from ankle_ocp.errors import BadInput
from ankle_ocp.rom import Rom

FORMAT = "ankle-ocp rom assessment"
VERSION = 1
KEYS = ("df", "pf", "inv", "ev")


def assessment_dict(assessment, *, model_file: str, model_hash: str, rig_id: str, measured_on: str) -> dict:
    """The JSON document of a :class:`hil.rom_assess.RomAssessment` (not yet accepted)."""
    dirs = {}
    for d in assessment.directions:
        dirs[d.name.lower()] = {"rom_deg": _round(d.onset_deg), "reached_deg": _round(d.reached_deg),
                                "cap_deg": _round(d.cap_deg), "stopped_by": d.stopped_by,
                                "free_current_a": [_round(x, 3) for x in d.free_current_a],
                                "current_at_onset_a": [_round(x, 3) for x in d.current_at_onset_a]}
    return {"format": FORMAT, "version": VERSION, "measured_on": measured_on, "model": model_file,
            "model_hash": model_hash, "side": assessment.side, "rig_id": rig_id, "speed_dps": assessment.speed_dps,
            "margin_a": assessment.margin_a, "current_limit_a": list(assessment.current_limit_a),
            "directions": dirs, "rom_deg": {k: dirs[k]["rom_deg"] if k in dirs else None for k in KEYS},
            "accepted": None}


def _round(x, nd: int = 2):
    return None if x is None or not math.isfinite(float(x)) else round(float(x), nd)


def write_assessment(doc: dict, path: str | Path) -> None:
    """Write (replace) the assessment, atomically (a crash leaves the old file or the new one)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(path)


def read_assessment(path: str | Path) -> dict:
    """Read and check a rom assessment; BadInput naming the file and field on anything else."""
    src = str(path)
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BadInput("no such file", file=src) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"not JSON ({exc.__class__.__name__})", file=src) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise BadInput(f"not a rom assessment (expected \"format\": \"{FORMAT}\")", file=src)
    if doc.get("version") != VERSION:
        raise BadInput(f"version {doc.get('version')!r} (this ankle-ocp reads version {VERSION})", file=src,
                       where="field version")
    rom = doc.get("rom_deg")
    if not isinstance(rom, dict) or set(rom) != set(KEYS):
        raise BadInput(f"expected rom_deg with {', '.join(KEYS)}", file=src, where="field rom_deg")
    for k in KEYS:
        _angle(rom[k], src, f"rom_deg.{k}", allow_null=True)
    acc = doc.get("accepted")
    if acc is not None:
        if not isinstance(acc, dict) or not isinstance(acc.get("rom_deg"), dict) or set(acc["rom_deg"]) != set(KEYS):
            raise BadInput("expected null or {by, on, rom_deg}", file=src, where="field accepted")
        for k in KEYS:
            _angle(acc["rom_deg"][k], src, f"accepted.rom_deg.{k}", allow_null=True)
    return doc


def _angle(v: Any, src: str, where: str, allow_null: bool) -> None:
    if v is None and allow_null:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < float(v) <= 90):
        raise BadInput(f"expected an angle in (0, 90] degrees{' or null' if allow_null else ''}, got {v!r}",
                       file=src, where=f"field {where}")


def accept(doc: dict, by: str, on: str) -> dict:
    """The document accepted by ``by`` on ``on``: the measured ROM becomes the accepted one."""
    if not any(doc["rom_deg"][k] is not None for k in KEYS):
        raise BadInput("no direction was measured (no resistance found up to any cap): nothing to accept")
    out = dict(doc)
    out["accepted"] = {"by": by, "on": on, "rom_deg": dict(doc["rom_deg"])}
    return out


def accepted_rom(doc: dict, fallback: Rom, source: str = "rom assessment") -> Rom:
    """The accepted ROM, each direction not measured taken from ``fallback`` (the protocol's).
    BadInput when no clinician has accepted it."""
    acc = doc.get("accepted")
    if acc is None:
        raise BadInput("measured but not accepted by a clinician yet (ankle-ocp rom --accept FILE)", file=source,
                       where="field accepted")
    vals = [acc["rom_deg"][k] if acc["rom_deg"][k] is not None else getattr(fallback, k) for k in KEYS]
    return Rom(*(float(v) for v in vals))
