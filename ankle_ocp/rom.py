"""The patient's range of motion (ROM): how far each joint may be taken, in clinical terms."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ankle_ocp.errors import BadInput
from ankle_ocp.model import PatientModel


@dataclass(frozen=True)
class Rom:
    """Patient range of motion, degrees (all positive): dorsiflexion, plantarflexion, inversion, eversion.

    The protocol's ``[rom_deg]`` (the plan never exceeds it) and the excitation design's ``--rom``
    (the poses and the path between them stay inside it) are both this type. ``Rom()`` is the one
    project default, :data:`DEFAULT_ROM`: the normal adult active range of the AAOS (DF 20, PF 50,
    INV 35, EV 15), the example range of docs/formats.md#protocol-toml and the default protocol's.
    """

    df: float = 20.0
    pf: float = 50.0
    inv: float = 35.0
    ev: float = 15.0

    def text(self) -> str:
        """``DF,PF,INV,EV`` as the ``--rom`` option takes it."""
        return f"{self.df:g},{self.pf:g},{self.inv:g},{self.ev:g}"

    @classmethod
    def parse(cls, text: str, option: str = "--rom") -> "Rom":
        parts = [p.strip() for p in str(text).split(",")]
        names = ("DF", "PF", "INV", "EV")
        if len(parts) != 4:
            raise BadInput(f"expected four comma-separated angles DF,PF,INV,EV in degrees (e.g. {DEFAULT_ROM.text()}), "
                           f"got {text!r}", where=option)
        vals = []
        for name, p in zip(names, parts):
            try:
                v = float(p)
            except ValueError:
                raise BadInput(f"{name}: expected a number in degrees, got {p!r}", where=option) from None
            if not math.isfinite(v) or v <= 0:
                raise BadInput(f"{name}: expected a positive finite angle in degrees, got {p!r}", where=option)
            if v > 90:
                raise BadInput(f"{name} = {v:g} deg is beyond any ankle's range (max 90 deg)", where=option)
            vals.append(v)
        return cls(*vals)

    def joint_limits_deg(self, model: PatientModel, margin_deg: float = 0.0
                         ) -> tuple[tuple[float, float], tuple[float, float]]:
        """((lo, hi) of α, (lo, hi) of β) in degrees for ``model`` (signs from the clinical convention)."""
        s_df, s_inv = model.clinical_signs()
        a = sorted((s_df * (self.df - margin_deg), -s_df * (self.pf - margin_deg)))
        b = sorted((s_inv * (self.inv - margin_deg), -s_inv * (self.ev - margin_deg)))
        return (a[0], a[1]), (b[0], b[1])

    def joint_box_rad(self, nominal_deg, margin_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) bounds on (α, β) in radians for the nominal axes (signs from the clinical convention)."""
        a, b = self.joint_limits_deg(PatientModel(*nominal_deg), margin_deg)
        return np.radians([a[0], b[0]]), np.radians([a[1], b[1]])


@dataclass(frozen=True)
class EndRange:
    """How fast a plan may take a joint toward an end of its ROM: ``floor + gain × the distance
    left`` (deg/s), on top of the exercise's own speed cap.

    A wrong zero or a wrong model meets the foot's real end before the plan's end, at whatever speed
    the plan has there; the motor's current cannot rise before the contact, so the drive's inertia
    (about 0.6 kg·m² at a gimbal through the worm) carries the foot on by its speed. Slowing in
    proportion to the distance left keeps a contact up to ``(v − floor)/gain`` degrees early as slow
    as ``v``: with the defaults, a zero 8° off meets the foot at 13°/s or less, whatever the
    protocol's speed (docs/safety.md H56).
    """

    floor_dps: float = 5.0
    gain_per_s: float = 1.0

    def cap_dps(self, distance_deg) -> np.ndarray:
        """The speed allowed toward an end ``distance_deg`` away (deg/s)."""
        return self.floor_dps + self.gain_per_s * np.maximum(np.asarray(distance_deg, dtype=float), 0.0)

    def worst_step(self, joint_deg: np.ndarray, dt: float, bounds) -> tuple[float, int, int, float, float]:
        """Over the steps of sampled joint angles, the worst ratio of the speed toward an end to the
        speed allowed at the step's midpoint (``bounds``: ((lo, hi) of α, (lo, hi) of β), degrees):
        (ratio, step, joint, signed speed deg/s, distance left deg); ratio 0 when nothing moves."""
        q = np.asarray(joint_deg, dtype=float)[:, :2]
        if len(q) < 2:
            return 0.0, 0, 0, 0.0, 0.0
        v, mid = np.diff(q, axis=0) / dt, 0.5 * (q[1:] + q[:-1])
        lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
        left = np.where(v >= 0, hi - mid, mid - lo)
        ratio = np.abs(v) / self.cap_dps(left)
        k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        return float(ratio[k, j]), int(k), int(j), float(v[k, j]), float(left[k, j])

    def excess(self, joint_deg: np.ndarray, dt: float, bounds) -> float:
        """The worst ratio of :meth:`worst_step`."""
        return self.worst_step(joint_deg, dt, bounds)[0]


#: the planner's end-range speed (the protocol's ROM, every exercise)
END_RANGE = EndRange()

#: the project's one default ROM (design, plan, protocol, the population envelope, simulate)
DEFAULT_ROM = Rom()
