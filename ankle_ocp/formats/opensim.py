"""OpenSim model (``.osim``) of the patient's ankle and joint-angle motions (``.mot``), written as text.

The model: ground is the tibia (the ISB frame of Wu et al. 2002 = the rig frame A: X anterior,
Y superior, Z to the right), a ``talus`` body on a PinJoint about the TTJ axis through b, a
``calcaneus`` (foot) body on a PinJoint about the STJ axis through c, and a ``heel`` marker at P.
A PinJoint turns about the common Z of its two offset frames, so each parent offset frame takes
Z onto the axis and the child's undoes it: the bodies' frames are A-aligned at neutral, as the
project's links. Each joint's Z is the axis signed so that the coordinates read as clinicians
and OpenSim's gait models do (``ankle_angle_r`` > 0 dorsiflexion, ``subtalar_angle_r`` > 0
inversion; ``_l`` for a left foot), in radians in the model and degrees in the ``.mot``.
Written without the ``opensim`` package (an optional extra): the XML is OpenSim 4's.
"""
from __future__ import annotations

from xml.sax.saxutils import escape

import numpy as np

from ankle_ocp import kinematics as kin
from ankle_ocp.model import DEFAULT_POSITIONS_RIG, PatientModel
from ankle_ocp.rom import Rom
from ankle_ocp.segments import BODY_MASS_KG, FOOT_LENGTH_M, REFERENCE, Segment, foot_segment, talus_segment

OPENSIM_VERSION = "40000"
MARKER = "heel"


def coordinate_names(side: str) -> tuple[str, str]:
    """The coordinates of a ``side`` foot, named as in OpenSim's gait models."""
    s = "r" if side == "right" else "l"
    return f"ankle_angle_{s}", f"subtalar_angle_{s}"


def _v(x) -> str:
    return " ".join(f"{float(c) + 0.0:.12g}" for c in x)


def _body(name: str, seg: Segment, com_m: np.ndarray) -> str:
    return (f'        <Body name="{name}">\n          <mass>{seg.mass_kg:.6g}</mass>\n'
            f'          <mass_center>{_v(com_m)}</mass_center>\n'
            f'          <inertia>{_v(seg.inertia_kgm2)} 0 0 0</inertia>\n        </Body>\n')


def _pin(name: str, parent: str, child: str, at: np.ndarray, R: np.ndarray, coordinate: str,
         lo: float, hi: float) -> str:
    parent_path = "/ground" if parent == "ground" else f"/bodyset/{parent}"
    rot = _v(kin.xyz_body_angles(R))
    return (f'        <PinJoint name="{name}">\n'
            f'          <socket_parent_frame>{parent}_offset</socket_parent_frame>\n'
            f'          <socket_child_frame>{child}_offset</socket_child_frame>\n'
            f'          <coordinates>\n            <Coordinate name="{coordinate}">\n'
            f'              <default_value>0</default_value>\n              <range>{lo:.9g} {hi:.9g}</range>\n'
            f'              <clamped>true</clamped>\n              <locked>false</locked>\n'
            f'            </Coordinate>\n          </coordinates>\n'
            f'          <frames>\n'
            f'            <PhysicalOffsetFrame name="{parent}_offset">\n'
            f'              <socket_parent>{parent_path}</socket_parent>\n'
            f'              <translation>{_v(at)}</translation>\n              <orientation>{rot}</orientation>\n'
            f'            </PhysicalOffsetFrame>\n'
            f'            <PhysicalOffsetFrame name="{child}_offset">\n'
            f'              <socket_parent>/bodyset/{child}</socket_parent>\n'
            f'              <translation>0 0 0</translation>\n              <orientation>{rot}</orientation>\n'
            f'            </PhysicalOffsetFrame>\n          </frames>\n        </PinJoint>\n')


def to_osim(model: PatientModel, rom: Rom, *, name: str = "ankle", body_mass_kg: float = BODY_MASS_KG,
            foot_length_m: float = FOOT_LENGTH_M) -> str:
    """The ``.osim`` text (metres, radians; see the module docstring); joint ranges = the ROM."""
    T, S = model.ttj_axis_rig(), model.stj_axis_rig()
    ab, bc, cP = (np.asarray(v, float) / 1000.0 for v in (model.positions_rig() or DEFAULT_POSITIONS_RIG))
    s_df, s_inv = model.clinical_signs()
    ankle, subtalar = coordinate_names(model.side)
    foot, talus = foot_segment(body_mass_kg, foot_length_m), talus_segment(body_mass_kg, foot_length_m)
    hinge = ("hinge points identified from the session's heel positions" if model.positions is not None else
             "WARNING: no hinge points were identified (the session had no heel positions); the paper's default "
             "hinge points are used, so segment lengths and the heel position are NOT this patient's")
    notes = (f"ankle-ocp: the two-hinge ankle of a {model.side} foot. Ground = the tibia, in the ISB ankle frame "
             f"(Wu et al. 2002, J Biomech 35:543-548) = the rig frame: X anterior, Y superior, Z to the right"
             f"{' (medial for this left foot; the model JSON stores its axes mirrored into a right foot)' if model.side == 'left' else ''}. "
             f"Axes (model JSON): TTJ ({model.theta_z_deg:.4f}, {model.theta_y_deg:.4f}) deg, "
             f"STJ ({model.phi_z_deg:.4f}, {model.phi_y_deg:.4f}) deg. {hinge}. "
             f"Coordinate ranges: the patient's ROM DF {rom.df:g}, PF {rom.pf:g}, INV {rom.inv:g}, EV {rom.ev:g} deg. "
             f"Masses: a reference adult ({body_mass_kg:g} kg, foot {foot_length_m * 1000:g} mm) after {REFERENCE}")
    d2r = np.pi / 180.0
    return ('<?xml version="1.0" encoding="UTF-8" ?>\n'
            f'<OpenSimDocument Version="{OPENSIM_VERSION}">\n  <Model name="{name}">\n'
            f'    <credits>ankle-ocp export-osim</credits>\n'
            f'    <publications>{escape(notes)}</publications>\n'
            '    <length_units>meters</length_units>\n    <force_units>N</force_units>\n'
            '    <gravity>0 -9.80665 0</gravity>\n'
            '    <BodySet name="bodyset">\n      <objects>\n'
            + _body("talus", talus, talus.com_m) + _body("calcaneus", foot, cP + foot.com_m)
            + '      </objects>\n    </BodySet>\n    <JointSet name="jointset">\n      <objects>\n'
            + _pin("tibiotalar", "ground", "talus", ab, kin.z_onto(s_df * T), ankle, -rom.pf * d2r, rom.df * d2r)
            + _pin("subtalar", "talus", "calcaneus", bc, kin.z_onto(s_inv * S), subtalar, -rom.ev * d2r,
                   rom.inv * d2r)
            + '      </objects>\n    </JointSet>\n    <MarkerSet name="markerset">\n      <objects>\n'
            f'        <Marker name="{MARKER}">\n          <socket_parent_frame>/bodyset/calcaneus</socket_parent_frame>\n'
            f'          <location>{_v(cP)}</location>\n          <fixed>true</fixed>\n        </Marker>\n'
            '      </objects>\n    </MarkerSet>\n  </Model>\n</OpenSimDocument>\n')


def mot_text(t_s: np.ndarray, columns: dict[str, np.ndarray], name: str = "ankle motion") -> str:
    """An OpenSim Storage (``.mot``, version 1) of coordinates in degrees over time."""
    t = np.asarray(t_s, float)
    cols = {k: np.asarray(v, float) for k, v in columns.items()}
    header = [name, "version=1", f"nRows={len(t)}", f"nColumns={1 + len(cols)}", "inDegrees=yes", "endheader",
              "\t".join(["time", *cols])]
    rows = ("\t".join(f"{x:.9g}" for x in (t[i], *(c[i] for c in cols.values()))) for i in range(len(t)))
    return "\n".join(header) + "\n" + "\n".join(rows) + "\n"


def clinical_motion(model: PatientModel, alpha_deg: np.ndarray, beta_deg: np.ndarray) -> dict[str, np.ndarray]:
    """The model's joint angles (α, β) as the ``.osim`` coordinates (dorsiflexion, inversion), degrees."""
    s_df, s_inv = model.clinical_signs()
    ankle, subtalar = coordinate_names(model.side)
    return {ankle: s_df * np.asarray(alpha_deg, float), subtalar: s_inv * np.asarray(beta_deg, float)}

