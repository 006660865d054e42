"""Small helpers shared by the sub-commands: parsing axis lists, guarding output files."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from ankle_ocp.errors import BadInput


def parse_axes(text: str, option: str = "--axes") -> tuple[float, float, float, float]:
    """``"TZ,TY,PZ,PY"`` in degrees → four floats, with a message a clinician can act on."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 4:
        raise BadInput(f"expected four comma-separated angles theta_z,theta_y,phi_z,phi_y in degrees (e.g. 10,79,42,22), got {text!r}", where=option)
    vals = []
    for name, p in zip(("theta_z", "theta_y", "phi_z", "phi_y"), parts):
        try:
            v = float(p)
        except ValueError:
            raise BadInput(f"{name}: expected a number in degrees, got {p!r}", where=option) from None
        if not math.isfinite(v):
            raise BadInput(f"{name}: expected a finite number, got {p!r}", where=option)
        vals.append(v)
    for name, v in zip(("theta_z", "phi_z"), (vals[0], vals[2])):
        if abs(v) > 90:
            raise BadInput(f"{name} = {v:g} deg: the elevation of an axis lies in [-90, 90] deg", where=option)
    return tuple(vals)  # type: ignore[return-value]


def output_path(path: str | Path, force: bool, option: str = "--out", default_name: str | None = None) -> Path:
    """Refuse to overwrite an existing file unless ``--force``: recorded data is never lost.

    With ``default_name``, a folder (an existing directory, or a path ending in ``/``) means "the
    session folder": the stage's standard file name inside it (``session.csv``, ``model.json``,
    ``plan.csv``, ``run_log.csv``; see :mod:`ankle_ocp.app.session_folder`).
    """
    p = Path(path)
    if default_name and (p.is_dir() or str(path).endswith(("/", "\\"))):
        p.mkdir(parents=True, exist_ok=True)
        p = p / default_name
    if p.exists() and not force:
        raise BadInput("already exists; pass --force to overwrite it", file=str(p), where=option)
    if p.exists() and p.is_dir():
        raise BadInput("is a directory, expected a file name", file=str(p), where=option)
    if not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    return p


def positive(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value!r}")
    return v


def non_negative(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value!r}")
    return v
