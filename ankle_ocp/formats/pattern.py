"""Identification patterns: where the gimbals are put to collect samples.

``paper``: outer gimbal at −10, −5, 5, 10°; at each, the inner gimbal at four evenly spaced
angles from −10° to 10° (16 samples, the paper's physical-rig protocol). ``grid:AMP_DEG:N``: an
N×N grid over ±AMP on both gimbals. Both are visited in a serpentine order so the rig never
jumps across the grid. A CSV file with ``psi_deg, theta_deg`` columns is also accepted
(:func:`read_pattern_csv`; :func:`write_pattern_csv` writes one, e.g. ``ankle-ocp design``).
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ankle_ocp.errors import BadInput
from ankle_ocp.formats.csvtext import header_row, number_cell, read_text, split_rows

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


def write_pattern_csv(path: str | Path, poses_deg: np.ndarray, arrival_s: np.ndarray,
                      comments: list[str] | None = None) -> Path:
    """``psi_deg, theta_deg, t_s`` (planned arrival time) after ``#`` comments: what
    :func:`read_pattern_csv` (``acquire --pattern PATTERN.csv``) reads."""
    path = Path(path)
    with open(path, "w", newline="") as f:
        for c in comments or []:
            f.write(f"# {c}\n")
        wr = csv.writer(f)
        wr.writerow(["psi_deg", "theta_deg", "t_s"])
        for (p, t), ts in zip(np.asarray(poses_deg, float), arrival_s):
            wr.writerow([f"{p:.4f}", f"{t:.4f}", f"{ts:.3f}"])
    return path


def read_pattern_csv(path: Path) -> np.ndarray:
    """The (ψ, θ) poses (n, 2) of a pattern CSV (``psi_deg``, ``theta_deg``; other columns ignored);
    :class:`BadInput` naming the file and line otherwise (also for a directory, UTF-16 or Latin-1
    text, ``;`` separators: :mod:`ankle_ocp.formats.csvtext`)."""
    src = str(path)
    _, rows = split_rows(read_text(path, "pattern CSV"))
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
    return np.array(poses, float)
