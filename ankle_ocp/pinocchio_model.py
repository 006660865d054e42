"""An independent model of the ankle chain in pinocchio, and its URDF.

Built from the patient model only (axes, hinge points), not from :mod:`ankle_ocp.kinematics`, so
tests can check one against the other: tibia (universe) → revolute joint about T through b →
talus → revolute joint about S through c → calcaneus/foot, with the heel point P as a frame.
Pinocchio's ``JointModelRevoluteUnaligned`` takes the arbitrary unit axes. The URDF puts each
axis into its joint's origin rotation (``<axis xyz="0 0 1"/>``, read alike by every URDF tool),
or, on request, writes it as ``<axis xyz=...>`` with frames aligned to A.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from ankle_ocp import kinematics as kin
from ankle_ocp.model import DEFAULT_POSITIONS_RIG, PatientModel
from ankle_ocp.rom import Rom
from ankle_ocp.segments import BODY_MASS_KG, FOOT_LENGTH_M, Segment, foot_segment, talus_segment

JOINTS = ("tibiotalar", "subtalar")
HEEL_FRAME = "heel"


def _chain_vectors(model: PatientModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    T, S = model.ttj_axis_rig(), model.stj_axis_rig()
    ab, bc, cP = model.positions_rig() or DEFAULT_POSITIONS_RIG
    return T, S, np.asarray(ab, float) / 1000.0, np.asarray(bc, float) / 1000.0, np.asarray(cP, float) / 1000.0


def build_model(model: PatientModel) -> pin.Model:
    """Pinocchio model (metres) of the two-hinge chain; q = [α, β] in radians; masses of
    :mod:`ankle_ocp.segments` (reference adult)."""
    T, S, ab, bc, cP = _chain_vectors(model)
    m = pin.Model()
    m.name = "ankle"
    foot, talus = foot_segment(), talus_segment()
    j1 = m.addJoint(0, pin.JointModelRevoluteUnaligned(T), pin.SE3(np.eye(3), ab), JOINTS[0])
    m.appendBodyToJoint(j1, pin.Inertia(talus.mass_kg, talus.com_m, np.diag(talus.inertia_kgm2)), pin.SE3.Identity())
    m.addFrame(pin.Frame("talus", j1, pin.SE3.Identity(), pin.FrameType.BODY))
    j2 = m.addJoint(j1, pin.JointModelRevoluteUnaligned(S), pin.SE3(np.eye(3), bc), JOINTS[1])
    m.appendBodyToJoint(j2, pin.Inertia(foot.mass_kg, cP + foot.com_m, np.diag(foot.inertia_kgm2)), pin.SE3.Identity())
    m.addFrame(pin.Frame("calcaneus", j2, pin.SE3.Identity(), pin.FrameType.BODY))
    m.addFrame(pin.Frame(HEEL_FRAME, j2, pin.SE3(np.eye(3), cP), pin.FrameType.OP_FRAME))
    return m


def foot_pose(pmodel: pin.Model, alpha_rad: float, beta_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(rotation of the foot, heel position in mm) from pinocchio's forward kinematics."""
    data = pmodel.createData()
    q = np.array([alpha_rad, beta_rad])
    pin.forwardKinematics(pmodel, data, q)
    pin.updateFramePlacements(pmodel, data)
    M = data.oMf[pmodel.getFrameId(HEEL_FRAME)]
    return M.rotation.copy(), M.translation.copy() * 1000.0


def heel_jacobian(pmodel: pin.Model, alpha_rad: float, beta_rad: float) -> np.ndarray:
    """6×2 Jacobian of the heel frame (world-aligned: linear m/rad; angular rad/rad)."""
    data = pmodel.createData()
    q = np.array([alpha_rad, beta_rad])
    return pin.computeFrameJacobian(pmodel, data, q, pmodel.getFrameId(HEEL_FRAME), pin.LOCAL_WORLD_ALIGNED)


def _xyz(v: np.ndarray) -> str:
    return " ".join(f"{x + 0.0:.12g}" for x in v)


#: URDF forms: ``rpy`` puts each axis into the joint's origin rotation with ``<axis xyz="0 0 1"/>``
#: (every URDF consumer reads that alike); ``axis`` writes the unit axis in ``<axis>`` directly
#: (the frames stay aligned with A; some tools, e.g. roboticstoolbox, mishandle such axes)
URDF_FORMS = ("rpy", "axis")


def _inertial(seg: Segment, com_m: np.ndarray, R_link: np.ndarray) -> str:
    """``<inertial>`` of a segment whose axes are A's, in a link frame rotated by ``R_link`` from A."""
    ix, iy, iz = seg.inertia_kgm2
    return (f'    <inertial><origin xyz="{_xyz(R_link.T @ com_m)}" rpy="{_xyz(pin.rpy.matrixToRpy(R_link.T))}"/>'
            f'<mass value="{seg.mass_kg:.6g}"/>\n      <inertia ixx="{ix:.6g}" iyy="{iy:.6g}" izz="{iz:.6g}" '
            f'ixy="0" ixz="0" iyz="0"/></inertial>\n')


def to_urdf(model: PatientModel, rom: Rom, *, form: str = "rpy", name: str = "ankle",
            body_mass_kg: float = BODY_MASS_KG, foot_length_m: float = FOOT_LENGTH_M) -> str:
    """URDF text of the chain (metres, radians) in frame A, joint limits from the patient's ROM.

    Joint ``q`` is the project's α (tibiotalar) and β (subtalar) with their signs; the heel link's
    frame is the foot's (R_foot = R(T, α)·R(S, β), at P). ``form`` is one of :data:`URDF_FORMS`.
    """
    if form not in URDF_FORMS:
        raise ValueError(f"form must be one of {URDF_FORMS}, got {form!r}")
    T, S, ab, bc, cP = _chain_vectors(model)
    (a_lo, a_hi), (b_lo, b_hi) = rom.joint_limits_deg(model)
    lo, hi = np.radians([a_lo, b_lo]), np.radians([a_hi, b_hi])
    s_df, s_inv = model.clinical_signs()
    # frame of each link relative to A at q = 0: identity in the axis form, +Z onto the axis in the rpy form
    R1, R2 = (kin.z_onto(T), kin.z_onto(S)) if form == "rpy" else (np.eye(3), np.eye(3))
    foot, talus = foot_segment(body_mass_kg, foot_length_m), talus_segment(body_mass_kg, foot_length_m)

    def joint(n: str, parent: str, child: str, xyz: np.ndarray, R_rel: np.ndarray, axis: np.ndarray, k: int,
              meaning: str) -> str:
        return (f'  <!-- {meaning} -->\n'
                f'  <joint name="{n}" type="revolute">\n    <parent link="{parent}"/><child link="{child}"/>\n'
                f'    <origin xyz="{_xyz(xyz)}" rpy="{_xyz(pin.rpy.matrixToRpy(R_rel))}"/>\n'
                f'    <axis xyz="{_xyz(axis)}"/>\n'
                f'    <limit lower="{lo[k]:.9g}" upper="{hi[k]:.9g}" effort="100" velocity="2"/>\n  </joint>\n')

    def clinical(word_pos: str, word_neg: str, sign: float) -> str:
        return f"q > 0 is {word_pos if sign > 0 else word_neg}"

    mirrored = ("a left foot: the model JSON stores its axes mirrored into a right foot (z -> -z); "
                "here they are as they are in the rig, Z pointing medially") if model.side == "left" else \
        "a right foot: Z lateral"
    hinge = ("hinge points identified from the session's heel positions" if model.positions is not None else
             "WARNING: no hinge points were identified (the session had no heel positions); the paper's "
             "default hinge points are used, so link lengths and the heel position are NOT this patient's")
    rom_text = f"DF {rom.df:g}, PF {rom.pf:g}, INV {rom.inv:g}, EV {rom.ev:g} deg"
    header = (
        f'<?xml version="1.0"?>\n'
        f'<!-- ankle-ocp: the two-hinge ankle of a {model.side} foot. -->\n'
        f'<!-- Frame: ISB ankle frame (Wu et al. 2002, J Biomech 35:543-548) of the tibia, = the rig frame A: '
        f'X anterior, Y superior, Z to the right; {mirrored}. Metres, radians. -->\n'
        f'<!-- Axes (model JSON, right-foot anatomical): TTJ (theta_z, theta_y) = ({model.theta_z_deg:.4f}, '
        f'{model.theta_y_deg:.4f}) deg, STJ (phi_z, phi_y) = ({model.phi_z_deg:.4f}, {model.phi_y_deg:.4f}) deg; '
        f'form "{form}". -->\n'
        f'<!-- {hinge}. -->\n'
        f'<!-- Joint limits: the patient\'s ROM {rom_text}. -->\n'
        f'<!-- Inertia: a reference adult ({body_mass_kg:g} kg, foot {foot_length_m * 1000:g} mm) after de Leva '
        f'1996, not measured; the rig is kinematic. -->\n'
        f'<robot name="{name}">\n')
    return (header
            + '  <link name="tibia"/>\n'
            + f'  <link name="talus">\n{_inertial(talus, talus.com_m, R1)}  </link>\n'
            + f'  <link name="calcaneus">\n{_inertial(foot, cP + foot.com_m, R2)}  </link>\n'
            + f'  <link name="{HEEL_FRAME}"/>\n'
            + joint(JOINTS[0], "tibia", "talus", ab, R1, np.array([0.0, 0.0, 1.0]) if form == "rpy" else T, 0,
                    "tibiotalar (TTJ) angle alpha: " + clinical("dorsiflexion", "plantarflexion", s_df))
            + joint(JOINTS[1], "talus", "calcaneus", R1.T @ bc, R1.T @ R2,
                    np.array([0.0, 0.0, 1.0]) if form == "rpy" else S, 1,
                    "subtalar (STJ) angle beta: " + clinical("inversion", "eversion", s_inv))
            + f'  <!-- the heel point P; its frame is the foot\'s, aligned with A at q = 0 -->\n'
            + f'  <joint name="heel_fixed" type="fixed">\n    <parent link="calcaneus"/><child link="{HEEL_FRAME}"/>\n'
              f'    <origin xyz="{_xyz(R2.T @ cP)}" rpy="{_xyz(pin.rpy.matrixToRpy(R2.T))}"/>\n  </joint>\n</robot>\n')


def load_urdf(path: str | Path) -> pin.Model:
    return pin.buildModelFromUrdf(str(path))
