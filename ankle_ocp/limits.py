"""Limits of the gimbal hardware (RIG.toml, docs/formats.md#rig-toml).

Built-in defaults (used when no ``--rig`` file is given, and for any key a file leaves out):

==========================  ====================  =====================================
field                       default               meaning
==========================  ====================  =====================================
``max_velocity_dps``        ``(30, 30)``          peak gimbal speed, outer / inner, °/s
``max_acceleration_dps2``   ``(60, 60)``          peak gimbal acceleration, °/s²
``max_jerk_dps3``           ``(300, 300)``        peak gimbal jerk, °/s³
``range_deg``               ``((-35, 35),)*2``    mechanical range of each gimbal, °
``control_rate_hz``         ``100``               rate of the plan's samples and the control loop
==========================  ====================  =====================================

Every value is validated on load: a non-positive (or non-numeric, wrongly shaped, unknown) field,
or one beyond what is physical (:data:`PHYSICAL`: 120 °/s, 2000 °/s², 50000 °/s³; a range within
±60°; 10 to 500 Hz), raises :class:`~ankle_ocp.errors.BadInput` naming the file and the field.
"""
from __future__ import annotations

import math
from ankle_ocp.formats.tomltext import read_toml
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ankle_ocp.errors import BadInput, shown

GIMBALS = ("outer", "inner")
#: what is physical for a gimbal of an ankle rig (RigLimits.validate refuses anything beyond):
#: field → (exclusive lower bound, inclusive upper bound)
PHYSICAL = {"max_velocity_dps": (0.0, 120.0), "max_acceleration_dps2": (0.0, 2000.0),
            "max_jerk_dps3": (0.0, 50000.0)}
MAX_RANGE_DEG = 60.0                  #: no ankle (and no gimbal of the rig) goes further from neutral
CONTROL_RATE_HZ = (10.0, 500.0)       #: the firmware's control loop cannot run outside this
_FIELDS = ("max_velocity_dps", "max_acceleration_dps2", "max_jerk_dps3", "range_deg", "control_rate_hz")


@dataclass
class RigLimits:
    """Per-gimbal kinematic limits ``[outer (ψ), inner (θ)]`` and the control rate."""

    max_velocity_dps: tuple[float, float] = (30.0, 30.0)
    max_acceleration_dps2: tuple[float, float] = (60.0, 60.0)
    max_jerk_dps3: tuple[float, float] = (300.0, 300.0)
    range_deg: tuple[tuple[float, float], tuple[float, float]] = ((-35.0, 35.0), (-35.0, 35.0))
    control_rate_hz: float = 100.0

    # --- convenience -------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Control period, s."""
        return 1.0 / float(self.control_rate_hz)

    @property
    def vmax(self) -> np.ndarray:
        return np.asarray(self.max_velocity_dps, dtype=float)

    @property
    def amax(self) -> np.ndarray:
        return np.asarray(self.max_acceleration_dps2, dtype=float)

    @property
    def jmax(self) -> np.ndarray:
        return np.asarray(self.max_jerk_dps3, dtype=float)

    @property
    def lower_deg(self) -> np.ndarray:
        return np.array([r[0] for r in self.range_deg], dtype=float)

    @property
    def upper_deg(self) -> np.ndarray:
        return np.array([r[1] for r in self.range_deg], dtype=float)

    def to_dict(self) -> dict[str, Any]:
        return {
            "max_velocity_dps": list(self.max_velocity_dps),
            "max_acceleration_dps2": list(self.max_acceleration_dps2),
            "max_jerk_dps3": list(self.max_jerk_dps3),
            "range_deg": [list(r) for r in self.range_deg],
            "control_rate_hz": self.control_rate_hz,
        }

    # --- validation / file -------------------------------------------------------------------
    def validate(self, source: str = "rig") -> "RigLimits":
        """Check every field; raise BadInput naming ``source`` and the field. Returns self."""
        for name in ("max_velocity_dps", "max_acceleration_dps2", "max_jerk_dps3"):
            val = getattr(self, name)
            pair = _pair(val, source, f"gimbal.{name}")
            for i, x in enumerate(pair):
                if x <= 0:
                    raise BadInput(f"must be positive, got {shown(x)} ({GIMBALS[i]} gimbal)", file=source,
                                   where=f"gimbal.{name}[{i}]")
                if x > PHYSICAL[name][1]:
                    raise BadInput(f"{x:g} is beyond what a gimbal of an ankle rig can do (at most "
                                   f"{PHYSICAL[name][1]:g}; {GIMBALS[i]} gimbal)", file=source, where=f"gimbal.{name}[{i}]")
            setattr(self, name, pair)
        rng = self.range_deg
        if not isinstance(rng, (list, tuple)) or len(rng) != 2:
            raise BadInput(f"expected [[lo, hi], [lo, hi]] (outer, inner), got {shown(rng)}", file=source,
                           where="gimbal.range_deg")
        out = []
        for i, r in enumerate(rng):
            lo, hi = _pair(r, source, f"gimbal.range_deg[{i}]")
            if not lo < 0 < hi:
                raise BadInput(f"range must contain neutral 0 (lo < 0 < hi), got [{lo:g}, {hi:g}]", file=source,
                               where=f"gimbal.range_deg[{i}]")
            if hi - lo <= 0:
                raise BadInput("range width must be positive", file=source, where=f"gimbal.range_deg[{i}]")
            if max(-lo, hi) > MAX_RANGE_DEG:
                raise BadInput(f"[{lo:g}, {hi:g}] deg goes beyond ±{MAX_RANGE_DEG:g} deg, further than any ankle "
                               "or gimbal moves (radians? counts?)", file=source, where=f"gimbal.range_deg[{i}]")
            out.append((lo, hi))
        self.range_deg = (out[0], out[1])
        rate = self.control_rate_hz
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate):
            raise BadInput(f"expected a number, got {shown(rate)}", file=source, where="gimbal.control_rate_hz")
        if rate <= 0:
            raise BadInput(f"must be positive, got {shown(rate)}", file=source, where="gimbal.control_rate_hz")
        if not CONTROL_RATE_HZ[0] <= rate <= CONTROL_RATE_HZ[1]:
            raise BadInput(f"{rate:g} Hz: expected {CONTROL_RATE_HZ[0]:g} to {CONTROL_RATE_HZ[1]:g} Hz (the "
                           "firmware's control loop)", file=source, where="gimbal.control_rate_hz")
        self.control_rate_hz = float(rate)
        return self

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "rig") -> "RigLimits":
        """From the ``[gimbal]`` table (or a dict with a ``gimbal`` key); missing keys take defaults."""
        if not isinstance(d, dict):
            raise BadInput("expected a table", file=source)
        if "gimbal" in d:
            unknown_top = [k for k in d if k != "gimbal"]
            if unknown_top:
                raise BadInput(f"unknown key {unknown_top[0]!r} (valid: [gimbal])", file=source, where=unknown_top[0])
            d = d["gimbal"]
            if not isinstance(d, dict):
                raise BadInput("expected a [gimbal] table", file=source, where="gimbal")
        unknown = [k for k in d if k not in _FIELDS]
        if unknown:
            raise BadInput(f"unknown key (valid: {', '.join(_FIELDS)})", file=source, where=f"gimbal.{unknown[0]}")
        return cls(**d).validate(source)

    @classmethod
    def load(cls, path: str | Path | None) -> "RigLimits":
        """Read RIG.toml; ``None`` gives the built-in defaults."""
        if path is None:
            return cls()
        path = Path(path)
        return cls.from_dict(read_toml(path, "rig"), source=path.name)


def _pair(val: Any, source: str, where: str) -> tuple[float, float]:
    if isinstance(val, (int, float)) and not isinstance(val, bool):
        val = (val, val)  # one number for both gimbals
    if not isinstance(val, (list, tuple, np.ndarray)) or len(val) != 2:
        raise BadInput(f"expected two numbers [outer, inner], got {shown(val)}", file=source, where=where)
    out = []
    for x in val:
        if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)) or not math.isfinite(x):
            raise BadInput(f"expected finite numbers, got {shown(x)}", file=source, where=where)
        out.append(float(x))
    return out[0], out[1]


DEFAULT_LIMITS = RigLimits()
