"""STUDY.toml (docs/formats.md#study-toml): who the patients are, which acquisition arms they get, what therapy they do.

Every problem is a :class:`~ankle_ocp.errors.BadInput` naming the file and the field (exit 2).
A study is frozen (hashable): its hash keys the rows already written, so a resumed run never mixes
rows of two different studies.
"""
from __future__ import annotations

import hashlib
import json
import math
from ankle_ocp.formats.tomltext import read_toml
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ankle_ocp.errors import BadInput, shown
from ankle_ocp.formats.pattern import parse_pattern
from trajectories.protocol import Protocol

#: the acquisition an arm can use (``pattern``); anything else is parsed as ``grid:AMP:N``
DESIGNED = ("paper", "one-shot", "session", "two-stage", "continuous")
PRIORS = ("anatomical", "fixed")
ROM_KEYS = ("df", "pf", "inv", "ev")
MAX_PATIENTS = 100_000


@dataclass(frozen=True)
class Arm:
    name: str
    pattern: str                    #: paper | grid:AMP:N | one-shot | session | two-stage | continuous
    first_s: float = 15.0           #: session / two-stage: the safe first stage
    rom_on: str = "all"             #: one-shot / continuous designs: ROM for all prior points or nominal


@dataclass(frozen=True)
class Study:
    source: str
    patients: int
    seed: int
    budget_s: float
    arms: tuple[Arm, ...]
    reference: str                  #: the arm the others are compared with
    prior: str = "anatomical"
    axes_deg: tuple[float, float, float, float] = (10.0, 79.0, 42.0, 22.0)
    jitter_deg: float = 1.0
    left_fraction: float = 0.0
    rom_deg: tuple[float, float, float, float] = (20.0, 40.0, 30.0, 15.0)
    rom_sd_deg: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    friction_spread: bool = True
    backlash_deg: tuple[float, float] = (0.0, 0.0)
    shift_counts: float = 0.5
    protocol: Protocol | None = None
    protocol_arms: tuple[str, ...] = ()

    def with_patients(self, n: int) -> "Study":
        return Study(**{**self.__dict__, "patients": int(n)})

    def fingerprint(self) -> str:
        """Short hash of everything that decides the rows (not the patient count: more patients only add rows)."""
        d = asdict(self)
        d.pop("source")
        d.pop("patients")
        if d["protocol"] is not None:
            d["protocol"].pop("source")
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _bad(src: str, where: str, msg: str) -> BadInput:
    return BadInput(msg, file=src, where=where)


def _table(d: dict, key: str, src: str, keys: tuple[str, ...]) -> dict:
    t = d.get(key, {})
    if not isinstance(t, dict):
        raise _bad(src, key, "expected a table")
    for k in t:
        if k not in keys:
            raise _bad(src, f"{key}.{k}", f"unknown key (valid: {', '.join(keys)})")
    return t


def _num(t: dict, key: str, where: str, src: str, default, *, lo: float = -math.inf, hi: float = math.inf,
         integer: bool = False):
    if key not in t:
        return default
    v = t[key]
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok or not math.isfinite(v):
        raise _bad(src, where, f"expected {'an integer' if integer else 'a number'}, got {shown(v)}")
    if not lo <= v <= hi:
        raise _bad(src, where, f"expected a value from {lo:g} to {hi:g}, got {v:g}")
    return int(v) if integer else float(v)


def _nums(t: dict, key: str, where: str, src: str, default, n: int, *, lo: float = -math.inf, hi: float = math.inf):
    if key not in t:
        return default
    v = t[key]
    if not isinstance(v, list) or len(v) != n:
        raise _bad(src, where, f"expected a list of {n} numbers, got {shown(v)}")
    return tuple(_num({"x": x}, "x", where, src, None, lo=lo, hi=hi) for x in v)


def _text(t: dict, key: str, where: str, src: str, default, choices: tuple[str, ...] | None = None):
    if key not in t:
        return default
    v = t[key]
    if not isinstance(v, str) or (choices and v not in choices):
        want = f"one of {', '.join(choices)}" if choices else "a string"
        raise _bad(src, where, f"expected {want}, got {shown(v)}")
    return v


def _arm(i: int, a: Any, src: str) -> Arm:
    where = f"arm[{i}]"
    if not isinstance(a, dict):
        raise _bad(src, where, "expected a table ([[arm]])")
    for k in a:
        if k not in ("name", "pattern", "first_s", "rom_on"):
            raise _bad(src, f"{where}.{k}", "unknown key (valid: name, pattern, first_s, rom_on)")
    pattern = _text(a, "pattern", f"{where}.pattern", src, None)
    if pattern is None:
        raise _bad(src, f"{where}.pattern", f"missing (one of {', '.join(DESIGNED)}, grid:AMP_DEG:N)")
    if pattern not in DESIGNED:
        try:
            parse_pattern(pattern) if pattern.startswith("grid:") else None
        except BadInput as exc:
            raise _bad(src, f"{where}.pattern", str(exc).split(": ", 1)[-1]) from None
        if not pattern.startswith("grid:"):
            raise _bad(src, f"{where}.pattern", f"expected one of {', '.join(DESIGNED)}, grid:AMP_DEG:N; got {pattern!r}")
    name = _text(a, "name", f"{where}.name", src, pattern)
    if not name or any(c in name for c in "/\\,\n"):
        raise _bad(src, f"{where}.name", f"expected a name without / \\ , or newline, got {name!r}")
    return Arm(name, pattern, _num(a, "first_s", f"{where}.first_s", src, 15.0, lo=1.0, hi=3600.0),
               _text(a, "rom_on", f"{where}.rom_on", src, "all", ("all", "nominal")))


def parse_study(d: Any, source: str = "study", base: Path | None = None) -> Study:
    """Validate a parsed STUDY.toml (see ``examples/study.toml``)."""
    src = source
    if not isinstance(d, dict):
        raise BadInput("expected a TOML table", file=src)
    for k in d:
        if k not in ("study", "patients", "rig", "arm", "protocol"):
            raise _bad(src, k, "unknown table (valid: study, patients, rig, arm, protocol)")
    st = _table(d, "study", src, ("patients", "seed", "budget_s", "reference"))
    pa = _table(d, "patients", src, ("prior", "axes_deg", "jitter_deg", "left_fraction", "rom_deg", "rom_sd_deg"))
    rg = _table(d, "rig", src, ("friction_spread", "backlash_deg", "shift_counts"))
    arms_d = d.get("arm")
    if not isinstance(arms_d, list) or not arms_d:
        raise _bad(src, "arm", "the study has no acquisition arms (add at least one [[arm]] table)")
    arms = tuple(_arm(i + 1, a, src) for i, a in enumerate(arms_d))
    names = [a.name for a in arms]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise _bad(src, "arm", f"two arms are named {dup!r}; give each a distinct name")
    reference = _text(st, "reference", "study.reference", src, names[0])
    if reference not in names:
        raise _bad(src, "study.reference", f"no arm is named {reference!r} (arms: {', '.join(names)})")
    friction = rg.get("friction_spread", True)
    if not isinstance(friction, bool):
        raise _bad(src, "rig.friction_spread", f"expected true or false, got {shown(friction)}")
    backlash = _nums(rg, "backlash_deg", "rig.backlash_deg", src, (0.0, 0.0), 2, lo=0.0, hi=2.0)
    if backlash[0] > backlash[1]:
        raise _bad(src, "rig.backlash_deg", f"expected [low, high] with low <= high, got {list(backlash)}")
    protocol, p_arms = None, ()
    if "protocol" in d:
        pt = d["protocol"]
        if not isinstance(pt, dict):
            raise _bad(src, "protocol", "expected a table")
        for k in pt:
            if k not in ("file", "arms"):
                raise _bad(src, f"protocol.{k}", "unknown key (valid: file, arms)")
        f = _text(pt, "file", "protocol.file", src, None)
        if f is None:
            raise _bad(src, "protocol.file", "missing: the therapy protocol TOML to plan and run for each patient")
        path = Path(f) if Path(f).is_absolute() or base is None else base / f
        protocol = Protocol.load(path)
        p_arms = pt.get("arms", names)
        if not isinstance(p_arms, list) or any(a not in names for a in p_arms):
            raise _bad(src, "protocol.arms", f"expected a list of arm names among {', '.join(names)}, got {shown(p_arms)}")
        p_arms = tuple(p_arms)
    return Study(
        source=src,
        patients=_num(st, "patients", "study.patients", src, 20, lo=1, hi=MAX_PATIENTS, integer=True),
        seed=_num(st, "seed", "study.seed", src, 0, lo=0, hi=2 ** 63 - 1, integer=True),
        budget_s=_num(st, "budget_s", "study.budget_s", src, 60.0, lo=5.0, hi=3600.0),
        arms=arms, reference=reference,
        prior=_text(pa, "prior", "patients.prior", src, "anatomical", PRIORS),
        axes_deg=_nums(pa, "axes_deg", "patients.axes_deg", src, (10.0, 79.0, 42.0, 22.0), 4, lo=-90.0, hi=180.0),
        jitter_deg=_num(pa, "jitter_deg", "patients.jitter_deg", src, 1.0, lo=0.0, hi=30.0),
        left_fraction=_num(pa, "left_fraction", "patients.left_fraction", src, 0.0, lo=0.0, hi=1.0),
        rom_deg=_nums(pa, "rom_deg", "patients.rom_deg", src, (20.0, 40.0, 30.0, 15.0), 4, lo=5.0, hi=90.0),
        rom_sd_deg=_nums(pa, "rom_sd_deg", "patients.rom_sd_deg", src, (0.0, 0.0, 0.0, 0.0), 4, lo=0.0, hi=30.0),
        friction_spread=friction, backlash_deg=backlash,
        shift_counts=_num(rg, "shift_counts", "rig.shift_counts", src, 0.5, lo=0.0, hi=0.5),
        protocol=protocol, protocol_arms=p_arms)


def load_study(path: str | Path) -> Study:
    """Read and validate STUDY.toml (a protocol ``file`` is relative to the study file)."""
    p = Path(path)
    return parse_study(read_toml(p, "study"), str(p), p.parent)
