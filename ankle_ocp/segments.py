"""Mass and inertia of the foot for the exports (URDF, OpenSim): a reference adult, not the patient.

The rig never uses them (it is kinematic: worm gears, no force sensing); URDF and OpenSim
consumers need positive, plausible masses. The foot segment follows de Leva (1996, male):
mass 1.37 % of body mass, centre of mass 44.15 % of the foot length anterior of the heel, radii
of gyration 25.7 % (about the medio-lateral axis), 24.5 % (vertical) and 12.4 % (long axis) of
the foot length. The talus is part of that segment; it gets a token 1 % of the foot's mass
as a small sphere so that every consumer loads a positive mass.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REFERENCE = ("de Leva P. Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters. "
             "J Biomech 1996;29(9):1223-30.")
#: de Leva's mean adult male, used unless the caller gives the patient's values
BODY_MASS_KG = 73.0
FOOT_LENGTH_M = 0.258


@dataclass(frozen=True)
class Segment:
    """Mass (kg), centre of mass (m, frame A axes; from the heel for the foot, from the TTJ hinge
    point for the talus) and principal moments of inertia about it (kg m², about X, Y, Z)."""

    mass_kg: float
    com_m: np.ndarray
    inertia_kgm2: np.ndarray


def foot_segment(body_mass_kg: float = BODY_MASS_KG, foot_length_m: float = FOOT_LENGTH_M) -> Segment:
    """The foot (calcaneus link): X anterior along the long axis, Y up, Z medio-lateral."""
    m = 0.0137 * body_mass_kg
    r = np.array([0.124, 0.245, 0.257]) * foot_length_m
    return Segment(m, np.array([0.4415 * foot_length_m, 0.0, 0.0]), m * r * r)


def talus_segment(body_mass_kg: float = BODY_MASS_KG, foot_length_m: float = FOOT_LENGTH_M) -> Segment:
    """A token talus: 1 % of the foot's mass as a solid sphere of radius 2 cm at the TTJ hinge point."""
    m = 0.01 * foot_segment(body_mass_kg, foot_length_m).mass_kg
    return Segment(m, np.zeros(3), np.full(3, 0.4 * m * 0.02 ** 2))
