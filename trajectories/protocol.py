"""Therapy protocol (PROTOCOL.toml, docs/formats.md#protocol-toml), validated strictly.

Every problem is reported as :class:`~ankle_ocp.errors.BadInput` with one line naming the file and
the field, e.g. ``protocol.toml: exercise[2].pf_deg: 60 exceeds rom_deg.pf = 50``. Exercises are
numbered from 1 in the order of the ``[[exercise]]`` tables (as in the plan's segment labels).

Keys
----
top level: ``rest_s`` (≥ 0, default 5), ``[rom_deg]`` (df, pf, inv, ev, all > 0, required),
``[[exercise]]`` (at least one). Per exercise: ``kind`` (dfpf | inev | circumduction), the end
points of that kind (dfpf: ``df_deg``, ``pf_deg``; inev: ``inv_deg``, ``ev_deg``; circumduction:
all four), ``reps`` (integer > 0), ``max_speed_dps`` (> 0, cap on each joint's angular speed),
``hold_s`` (≥ 0, default 0), ``period_s`` (> 0, optional: paced mode, the time of one repetition).
End points are magnitudes in degrees (≥ 0, and not both zero; > 0 for circumduction), ≤ the ROM.
Everything must also be physical for a therapy session: ROM ≤ 90°, ``reps`` ≤ 1000, times ≤ 600 s,
``max_speed_dps`` 0.5 to 200, and the whole protocol at most 2 h (estimated before anything is
planned, so a typo cannot make a plan that fills the memory).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ankle_ocp.errors import BadInput, shown
from ankle_ocp.formats.tomltext import read_toml, write_toml
from ankle_ocp.rom import Rom

KINDS = ("dfpf", "inev", "circumduction")
END_KEYS = {
    "dfpf": ("df_deg", "pf_deg"),
    "inev": ("inv_deg", "ev_deg"),
    "circumduction": ("df_deg", "pf_deg", "inv_deg", "ev_deg"),
}
COMMON_KEYS = ("kind", "reps", "max_speed_dps", "hold_s", "period_s")
ROM_KEYS = ("df", "pf", "inv", "ev")
TOP_KEYS = ("rest_s", "rom_deg", "exercise")
DEFAULT_REST_S = 5.0
#: what is physical for a therapy session (beyond: a typo, refused before anything is planned)
MAX_REPS = 1000
MAX_TIME_S = 600.0            #: rest_s, hold_s, period_s
SPEED_DPS = (0.5, 200.0)      #: max_speed_dps
MAX_ROM_DEG = 90.0            #: no ankle goes further
MAX_SESSION_S = 2 * 3600.0    #: the whole protocol (estimated before planning; the plan's size follows)
DEFAULT_PROTOCOL = Path(__file__).with_name("default_protocol.toml")


@dataclass(frozen=True)
class Exercise:
    kind: str
    index: int  #: 1-based position in the file
    reps: int
    max_speed_dps: float
    hold_s: float = 0.0
    period_s: float | None = None
    df_deg: float = 0.0
    pf_deg: float = 0.0
    inv_deg: float = 0.0
    ev_deg: float = 0.0

    @property
    def label(self) -> str:
        return f"{self.kind}[{self.index}]"

    @property
    def field(self) -> str:
        """Prefix of this exercise's fields in error messages."""
        return f"exercise[{self.index}]"


@dataclass(frozen=True)
class Protocol:
    rest_s: float
    rom: Rom
    exercises: tuple[Exercise, ...]
    source: str = "protocol"

    def with_rom(self, rom: Rom, source: str) -> "Protocol":
        """This protocol with another ROM (a clinician's accepted measurement, ``source``): refused
        (BadInput) when an exercise goes further than it allows."""
        for ex in self.exercises:
            for key in END_KEYS[ex.kind]:
                v, limit = getattr(ex, key), getattr(rom, key[:-4])
                if v > limit:
                    raise BadInput(f"{v:g} exceeds the accepted ROM {key[:-4].upper()} {limit:g} deg of {source}",
                                   file=self.source, where=f"{ex.field}.{key}")
        return dataclasses.replace(self, rom=rom)

    @classmethod
    def load(cls, path: str | Path | None = None) -> "Protocol":
        """Read and validate PROTOCOL.toml (``None``: the built-in default protocol)."""
        path = DEFAULT_PROTOCOL if path is None else Path(path)
        return cls.from_dict(read_toml(path, "protocol"), source=str(path))

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "protocol") -> "Protocol":
        def bad(where: str, msg: str) -> BadInput:
            return BadInput(msg, file=source, where=where)

        def number(obj: dict, key: str, where: str, *, positive: bool = False, lo: float | None = None,
                   hi: float | None = None, unit: str = "") -> float:
            if key not in obj:
                raise bad(where, "missing (required)")
            v = obj[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise bad(where, f"expected a number, got {shown(v)}")
            if positive and v <= 0:
                raise bad(where, f"must be positive, got {shown(v)}")
            if not positive and v < 0:
                raise bad(where, f"must not be negative, got {shown(v)}")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                rng = f"{lo:g} to {hi:g}" if lo is not None else f"at most {hi:g}"
                raise bad(where, f"{v:g}{unit} is not physical for a therapy session (expected {rng}{unit})")
            return float(v)

        if not isinstance(d, dict):
            raise BadInput("expected a TOML table", file=source)
        for k in d:
            if k not in TOP_KEYS:
                raise bad(k, f"unknown key (valid: {', '.join(TOP_KEYS)})")
        rest_s = number(d, "rest_s", "rest_s", hi=MAX_TIME_S, unit=" s") if "rest_s" in d else DEFAULT_REST_S
        rom_d = d.get("rom_deg")
        if not isinstance(rom_d, dict):
            raise bad("rom_deg", "missing [rom_deg] table (df, pf, inv, ev)" if rom_d is None else "expected a table")
        for k in rom_d:
            if k not in ROM_KEYS:
                raise bad(f"rom_deg.{k}", f"unknown key (valid: {', '.join(ROM_KEYS)})")
        rom = Rom(*(number(rom_d, k, f"rom_deg.{k}", positive=True, hi=MAX_ROM_DEG, unit=" deg") for k in ROM_KEYS))
        exs = d.get("exercise")
        if exs is None or (isinstance(exs, list) and not exs):
            raise bad("exercise", "the protocol has no exercises (add at least one [[exercise]] table)")
        if not isinstance(exs, list) or not all(isinstance(e, dict) for e in exs):
            raise bad("exercise", "expected [[exercise]] tables")
        exercises = []
        for i, e in enumerate(exs, start=1):
            p = f"exercise[{i}]"
            kind = e.get("kind")
            if kind is None:
                raise bad(f"{p}.kind", f"missing (valid: {', '.join(KINDS)})")
            if kind not in KINDS:
                raise bad(f"{p}.kind", f"unknown exercise kind {shown(kind)} (valid: {', '.join(KINDS)})")
            valid = COMMON_KEYS + END_KEYS[kind]
            for k in e:
                if k not in valid:
                    raise bad(f"{p}.{k}", f"unknown key for kind {kind!r} (valid: {', '.join(valid)})")
            reps = e.get("reps")
            if reps is None:
                raise bad(f"{p}.reps", "missing (required)")
            if isinstance(reps, bool) or not isinstance(reps, int):
                raise bad(f"{p}.reps", f"expected a whole number, got {shown(reps)}")
            if reps <= 0:
                raise bad(f"{p}.reps", f"must be positive, got {reps}")
            if reps > MAX_REPS:
                raise bad(f"{p}.reps", f"{reps} is not physical for a therapy session (expected 1 to {MAX_REPS})")
            speed = number(e, "max_speed_dps", f"{p}.max_speed_dps", positive=True, lo=SPEED_DPS[0], hi=SPEED_DPS[1],
                           unit=" deg/s")
            hold = number(e, "hold_s", f"{p}.hold_s", hi=MAX_TIME_S, unit=" s") if "hold_s" in e else 0.0
            period = (number(e, "period_s", f"{p}.period_s", positive=True, hi=MAX_TIME_S, unit=" s")
                      if "period_s" in e else None)
            ends: dict[str, float] = {}
            for k in END_KEYS[kind]:
                v = number(e, k, f"{p}.{k}", positive=(kind == "circumduction"))
                rom_key = k[:-4]
                limit = getattr(rom, rom_key)
                if v > limit:
                    raise bad(f"{p}.{k}", f"{v:g} exceeds rom_deg.{rom_key} = {limit:g}")
                ends[k] = v
            if sum(ends.values()) <= 0:
                raise bad(f"{p}.{END_KEYS[kind][0]}", "the end points are both zero: nothing to move")
            exercises.append(Exercise(kind=kind, index=i, reps=reps, max_speed_dps=speed, hold_s=hold,
                                      period_s=period, **ends))
        total = rest_s * (len(exercises) - 1)
        for ex in exercises:
            travel = 2.0 * (ex.df_deg + ex.pf_deg + ex.inv_deg + ex.ev_deg)   # one rep goes out and back, at least
            per_rep = max(ex.period_s or 0.0, travel / ex.max_speed_dps) + 2.0 * ex.hold_s
            total += ex.reps * per_rep
            if total > MAX_SESSION_S:
                raise bad(f"{ex.field}.reps", f"the protocol would take at least {total / 60:.0f} min by here "
                                              f"({ex.reps} reps of at least {per_rep:.1f} s); at most "
                                              f"{MAX_SESSION_S / 60:.0f} min are planned in one session")
        return cls(rest_s=rest_s, rom=rom, exercises=tuple(exercises), source=source)

    def to_dict(self) -> dict[str, Any]:
        """The protocol as PROTOCOL.toml's tables (:meth:`from_dict` reads it back equal)."""
        exercises = []
        for e in self.exercises:
            d: dict[str, Any] = {"kind": e.kind, **{k: getattr(e, k) for k in END_KEYS[e.kind]}, "reps": e.reps,
                                 "max_speed_dps": e.max_speed_dps, "hold_s": e.hold_s}
            if e.period_s is not None:
                d["period_s"] = e.period_s
            exercises.append(d)
        return {"rest_s": self.rest_s, "rom_deg": {k: getattr(self.rom, k) for k in ROM_KEYS}, "exercise": exercises}

    def within(self, rom: Rom) -> tuple["Protocol", list[str]]:
        """This protocol for a patient whose ROM is ``rom``: ``[rom_deg]`` replaced by it and every end
        point beyond it brought to it; (the protocol, one line per end point so brought in)."""
        notes, exercises = [], []
        for e in self.exercises:
            ends = {}
            for k in END_KEYS[e.kind]:
                limit = getattr(rom, k[:-4])
                if getattr(e, k) > limit:
                    notes.append(f"{e.field}.{k} {getattr(e, k):g} deg is beyond the patient's ROM "
                                 f"{k[:-4].upper()} {limit:g} deg: planned to {limit:g} deg")
                    ends[k] = limit
            exercises.append(replace(e, **ends))
        return replace(self, rom=rom, exercises=tuple(exercises)), notes


def write_protocol(protocol: Protocol, path: str | Path, comments: tuple[str, ...] = ()) -> Path:
    """Write ``protocol`` as PROTOCOL.toml (``comments`` first): :meth:`Protocol.load` reads it back equal."""
    return write_toml(path, protocol.to_dict(), comments)

