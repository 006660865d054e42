"""The axes in the terms clinicians use, with normal ranges from the literature.

Right-foot frame A: X anterior, Y up, Z lateral (a left foot's model is stored mirrored into it).

* Subtalar (STJ): *inclination* = angle between the axis and the transverse (X-Z) plane, i.e.
  φz; *medial deviation* = angle of its transverse-plane projection from the foot's long axis
  (+X) towards medial, i.e. φy. Normal: 42° ± 9° (range 20.5-68.5°) and 23° ± 11° (range 4-47°),
  Isman & Inman 1969 (n = 46 cadaver feet), as quoted by Inman 1976.
* Tibiotalar (TTJ): *frontal-plane inclination* = angle of the axis' frontal-plane (Y-Z)
  projection from the medio-lateral line, positive when the medial end is higher; Inman 1976
  found the empirical axis 82.7° ± 3.7° from the vertical (range 74-94°), i.e. 7.3° ± 3.7° from
  the medio-lateral line with the medial end up. *Transverse-plane rotation* = angle of its
  transverse (X-Z) projection from the medio-lateral line, positive when the medial end is
  anterior (the lateral malleolus posterior); Inman 1976 reports the axis about 6° (± 7°) off the
  perpendicular to the foot's long axis (84° to it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The population prior of the axes, (θz, θy, φz, φy) in degrees, right-foot frame (mean, sd): the
#: STJ from Isman & Inman 1969 (42 ± 9, 23 ± 11), the TTJ's inclination from Inman 1976 (7.3 ± 3.7)
#: and its transverse direction the nominal 80° with an assumed ± 6° spread. The excitation design
#: and the run-time population envelope both take their plausible patients from it.
AXIS_PRIOR_MEAN_DEG = (7.3, 80.0, 42.0, 23.0)
AXIS_PRIOR_SD_DEG = (3.7, 6.0, 9.0, 11.0)

REFERENCES = {
    "isman1969": "Isman RE, Inman VT. Anthropometric studies of the human foot and ankle. "
                 "Bulletin of Prosthetics Research 1969;10(11):97-129.",
    "inman1976": "Inman VT. The Joints of the Ankle. Baltimore: Williams & Wilkins; 1976.",
}


@dataclass(frozen=True)
class ClinicalAngle:
    name: str
    value_deg: float
    mean_deg: float
    sd_deg: float
    low_deg: float
    high_deg: float
    reference: str
    high_word: str  # plain word when above the range
    low_word: str

    def flag(self) -> str | None:
        """Plain-language flag when outside the literature's observed range, else None."""
        if self.value_deg > self.high_deg:
            return f"{self.name} of {self.value_deg:.1f} deg is {self.high_word} beyond the normal range ({self.low_deg:g} to {self.high_deg:g} deg)"
        if self.value_deg < self.low_deg:
            return f"{self.name} of {self.value_deg:.1f} deg is {self.low_word} beyond the normal range ({self.low_deg:g} to {self.high_deg:g} deg)"
        return None

    def z_score(self) -> float:
        return (self.value_deg - self.mean_deg) / self.sd_deg


def clinical_angles(ttj_axis: np.ndarray, stj_axis: np.ndarray) -> list[ClinicalAngle]:
    """Clinical description of canonical (anatomical-frame) axes; see the module docstring."""
    T = np.asarray(ttj_axis, float)
    S = np.asarray(stj_axis, float)
    stj_incl = math.degrees(math.asin(max(-1.0, min(1.0, S[1]))))
    stj_dev = math.degrees(math.atan2(-S[2], S[0]))
    ttj_front = math.degrees(math.atan2(T[1], -T[2]))
    ttj_trans = math.degrees(math.atan2(T[0], -T[2]))
    return [
        ClinicalAngle("subtalar inclination", stj_incl, 42.0, 9.0, 20.5, 68.5, "isman1969",
                      "steeper (more vertical)", "flatter (more horizontal)"),
        ClinicalAngle("subtalar medial deviation", stj_dev, 23.0, 11.0, 4.0, 47.0, "isman1969",
                      "medially deviated", "laterally deviated"),
        ClinicalAngle("tibiotalar frontal-plane inclination", ttj_front, 7.3, 3.7, -4.0, 16.0, "inman1976",
                      "tilted (medial end up)", "tilted (lateral end up)"),
        ClinicalAngle("tibiotalar transverse-plane rotation", ttj_trans, 6.0, 7.0, -8.0, 20.0, "inman1976",
                      "externally rotated", "internally rotated"),
    ]
