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


#: the project's one default ROM (design, plan, protocol, the population envelope, simulate)
DEFAULT_ROM = Rom()
