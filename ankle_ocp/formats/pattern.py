"""Identification patterns: where the gimbals are put to collect samples.

``paper``: outer gimbal at −10, −5, 5, 10°; at each, the inner gimbal at four evenly spaced
angles from −10° to 10° (16 samples, the paper's physical-rig protocol). ``grid:AMP_DEG:N``: an
N×N grid over ±AMP on both gimbals. Both are visited in a serpentine order so the rig never
jumps across the grid. A CSV file with ``psi_deg, theta_deg`` columns is also accepted
(:func:`read_pattern`; :func:`write_pattern_csv` writes one, e.g. ``ankle-ocp design``).

A designed pattern's ``#`` lines begin with ``key: value`` fields (:class:`PatternHeader`): what
it was designed for (side, ROM, budget) and the design's safety results (the path's excess
beyond the ROM, the population rule), which ``session`` reads before it drives the pattern; the
sentences after them are for the person reading the file. A pattern without the fields (an older
design, a hand-written file) is still read: its header fields are then ``None``.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ankle_ocp.errors import BadInput
from ankle_ocp.formats.csvtext import header_row, number_cell, parse_comments, read_text, split_rows
from ankle_ocp.rom import Rom

MAX_PATTERN_AMP_DEG = 35.0
MAX_PATTERN_POSES = 40000     #: grid:AMP:200 (the largest grid) has 40000


def _serpentine(psis: np.ndarray, thetas: np.ndarray) -> np.ndarray:
    rows = []
    for i, p in enumerate(psis):
        ts = thetas if i % 2 == 0 else thetas[::-1]
        rows.extend((p, t) for t in ts)
    return np.array(rows, float)


def paper_pattern() -> np.ndarray:
    return _serpentine(np.array([-10.0, -5.0, 5.0, 10.0]), np.linspace(-10.0, 10.0, 4))


def grid_pattern(amp_deg: float, n: int) -> np.ndarray:
    return _serpentine(np.linspace(-amp_deg, amp_deg, n), np.linspace(-amp_deg, amp_deg, n))


def parse_pattern(spec: str) -> np.ndarray:
    """(n, 2) array of (ψ, θ) in degrees from ``paper``, ``grid:AMP:N`` or a CSV path."""
    spec = spec.strip()
    if spec == "paper":
        return paper_pattern()
    if spec.startswith("grid:"):
        parts = spec.split(":")
        try:
            if len(parts) != 3:
                raise ValueError
            amp, n = float(parts[1]), int(parts[2])
        except ValueError:
            raise BadInput(f"expected grid:AMP_DEG:N (e.g. grid:20:7), got {spec!r}", where="--pattern") from None
        if not (0 < amp <= MAX_PATTERN_AMP_DEG):
            raise BadInput(f"grid amplitude must be in (0, {MAX_PATTERN_AMP_DEG:g}] deg, got {amp:g}", where="--pattern")
        if not (2 <= n <= 200):
            raise BadInput(f"grid size N must be between 2 and 200, got {n}", where="--pattern")
        return grid_pattern(amp, n)
    path = Path(spec)
    if path.suffix.lower() == ".csv":
        return read_pattern_csv(path)
    raise BadInput(f"unknown pattern {spec!r}; expected paper, grid:AMP_DEG:N or a PATTERN.csv", where="--pattern")


#: the value of ``population_safety:`` when the design's population rule was met
ESTABLISHED = "established"
#: ... when a rule was applied but not met (``design`` then writes nothing), or when there was none
NOT_ESTABLISHED = "not established"
NO_RULE = "none"


def _note(value: str) -> str:
    """A field's value without its trailing parenthesised note."""
    return value.split(" (", 1)[0].strip()


def _number(value: str | None) -> float | None:
    try:
        return float(_note(value)) if value is not None else None
    except ValueError:
        return None


def _numbers(value: str | None, n: int) -> tuple[float, ...] | None:
    try:
        vals = tuple(float(v) for v in _note(value).split(",")) if value is not None else ()
    except ValueError:
        return None
    return vals if len(vals) == n and all(math.isfinite(v) for v in vals) else None


@dataclass(frozen=True)
class PatternHeader:
    """The ``key: value`` fields a designed pattern begins with (:meth:`lines` writes them,
    :meth:`parse` reads them back); every field is ``None`` where the file does not give it."""

    designed_by: str | None = None            #: ``ankle-ocp design``
    stage: str | None = None                  #: one-shot, two-stage, stage 1 of 2, sequential (stage 2)
    side: str | None = None
    rom: Rom | None = None                    #: the ROM it keeps the foot inside
    budget_s: float | None = None             #: its time budget
    settle_s: float | None = None
    min_spacing_deg: float | None = None
    rom_on: str | None = None                 #: all: every prior point; nominal: the prior's mean
    nominal_excess_deg: float | None = None   #: beyond the ROM at the poses, for the prior's mean
    path_rom_excess_deg: float | None = None  #: beyond the ROM along the path between the poses (inf: unreachable)
    rom_margin_deg: float | None = None       #: how far the poses were pulled inside the ROM for it
    population_safety: str | None = None      #: ESTABLISHED, NOT_ESTABLISHED or NO_RULE
    safe_coverage: float | None = None        #: the fraction of the population the rule is about (0.999)
    unsafe_upper_bound: float | None = None   #: its upper confidence bound on the unsafe fraction
    safe_population: str | None = None        #: who that population is
    rest_model: str | None = None             #: edge-outward or uniform (the bound's measurement model)
    predicted_sd_deg: tuple[float, float] | None = None   #: the predicted bound, TTJ and STJ
    n_poses: int | None = None
    total_s: float | None = None              #: the planned tour, the return to neutral included

    _NOTES = {"rom": "DF,PF,INV,EV", "predicted_sd_deg": "TTJ,STJ, prior RMS",
              "path_rom_excess_deg": "along the path between the poses", "total_s": "incl. return to neutral"}

    @property
    def established(self) -> bool:
        """The population rule was met (for ``safe_coverage`` of ``safe_population``)."""
        return self.population_safety == ESTABLISHED

    def lines(self) -> list[str]:
        """The fields as ``key: value`` comment lines (without ``#``), the unset ones left out."""
        out = []
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            key = "rom_deg" if f.name == "rom" else f.name
            if isinstance(v, Rom):
                text = v.text()
            elif isinstance(v, tuple):
                text = ",".join(f"{x:.4g}" for x in v)
            elif isinstance(v, float):
                text = f"{v:.6g}" if f.name in ("safe_coverage", "unsafe_upper_bound") else f"{v:.2f}" \
                    if f.name.endswith("_deg") else f"{v:g}"
            else:
                text = str(v)
            note = self._NOTES.get(f.name)
            out.append(f"{key}: {text}" + (f" ({note})" if note else ""))
        return out

    @classmethod
    def parse(cls, comments: list[str] | None) -> "PatternHeader":
        """The fields of a pattern's comment lines; a field missing or unreadable is ``None``."""
        d = parse_comments([c.strip() for c in comments or []])
        rom = _numbers(d.get("rom_deg"), 4)
        sd = _numbers(d.get("predicted_sd_deg"), 2)
        n = _number(d.get("n_poses"))
        text = {k: (_note(d[k]) if k in d else None)
                for k in ("designed_by", "stage", "side", "rom_on", "population_safety", "safe_population",
                          "rest_model")}
        nums = {k: _number(d.get(k)) for k in ("budget_s", "settle_s", "min_spacing_deg", "nominal_excess_deg",
                                                 "path_rom_excess_deg", "rom_margin_deg", "safe_coverage",
                                                 "unsafe_upper_bound", "total_s")}
        return cls(rom=Rom(*rom) if rom is not None and min(rom) > 0 else None, predicted_sd_deg=sd,
                   n_poses=int(n) if n is not None and n.is_integer() else None, **text, **nums)


@dataclass(frozen=True)
class PatternFile:
    """A pattern CSV as read: its poses (n, 2) and its header."""

    poses_deg: np.ndarray
    header: PatternHeader
    source: str


def write_pattern_csv(path: str | Path, poses_deg: np.ndarray, arrival_s: np.ndarray,
                      comments: list[str] | None = None, header: PatternHeader | None = None) -> Path:
    """``psi_deg, theta_deg, t_s`` (planned arrival time) after the ``header`` fields and the ``#``
    comments: what :func:`read_pattern` (``acquire --pattern PATTERN.csv``) reads."""
    path = Path(path)
    with open(path, "w", newline="") as f:
        for c in (header.lines() if header is not None else []) + list(comments or []):
            f.write(f"# {c}\n")
        wr = csv.writer(f)
        wr.writerow(["psi_deg", "theta_deg", "t_s"])
        for (p, t), ts in zip(np.asarray(poses_deg, float), arrival_s):
            wr.writerow([f"{p:.4f}", f"{t:.4f}", f"{ts:.3f}"])
    return path


def read_pattern_csv(path: Path) -> np.ndarray:
    """The (ψ, θ) poses (n, 2) of a pattern CSV (:func:`read_pattern`)."""
    return read_pattern(path).poses_deg


def read_pattern(path: str | Path) -> PatternFile:
    """A pattern CSV: the (ψ, θ) poses (n, 2; ``psi_deg``, ``theta_deg``, other columns ignored)
    and the header's fields; :class:`BadInput` naming the file and line otherwise (also for a
    directory, UTF-16 or Latin-1 text, ``;`` separators: :mod:`ankle_ocp.formats.csvtext`)."""
    src = str(path)
    comments, rows = split_rows(read_text(path, "pattern CSV"))
    _, header = header_row(rows, ("psi_deg", "theta_deg"), src, "pattern file")
    ip, it = header.index("psi_deg"), header.index("theta_deg")
    poses = []
    for line, r in rows[1:]:
        if len(r) <= max(ip, it):
            raise BadInput("expected numbers in psi_deg and theta_deg", file=src, where=f"line {line}")
        p, t = (number_cell(r[i].strip(), src, f"line {line}, column {c}") for i, c in ((ip, "psi_deg"), (it, "theta_deg")))
        if max(abs(p), abs(t)) > MAX_PATTERN_AMP_DEG:
            raise BadInput(f"pose ({p:g}, {t:g}) deg outside ±{MAX_PATTERN_AMP_DEG:g} deg", file=src, where=f"line {line}")
        poses.append((p, t))
    if not poses:
        raise BadInput("no poses in pattern file", file=src)
    if len(poses) > MAX_PATTERN_POSES:
        raise BadInput(f"{len(poses)} poses: at most {MAX_PATTERN_POSES} are acquired in one session", file=src)
    return PatternFile(np.array(poses, float), PatternHeader.parse(comments), src)
