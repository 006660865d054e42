"""An independent model of the ankle chain in pinocchio, and its URDF.

Built from the patient model only (axes, hinge points), not from :mod:`ankle_ocp.kinematics`, so
tests can check one against the other: tibia (universe) → revolute joint about T through b →
talus → revolute joint about S through c → calcaneus/foot, with the heel point P as a frame.
Pinocchio's ``JointModelRevoluteUnaligned`` takes the arbitrary unit axes; URDF writes them as
``<axis xyz=...>`` on revolute joints and pinocchio reads them back the same way.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from ankle_ocp.model import DEFAULT_POSITIONS_RIG, PatientModel

JOINTS = ("tibiotalar", "subtalar")
HEEL_FRAME = "heel"


def _chain_vectors(model: PatientModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    T, S = model.ttj_axis_rig(), model.stj_axis_rig()
    ab, bc, cP = model.positions_rig() or DEFAULT_POSITIONS_RIG
    return T, S, np.asarray(ab, float) / 1000.0, np.asarray(bc, float) / 1000.0, np.asarray(cP, float) / 1000.0


def build_model(model: PatientModel) -> pin.Model:
    """Pinocchio model (metres) of the two-hinge chain; q = [α, β] in radians."""
    T, S, ab, bc, cP = _chain_vectors(model)
    m = pin.Model()
    m.name = "ankle"
    inertia = pin.Inertia(0.5, np.zeros(3), np.eye(3) * 1e-3)
    j1 = m.addJoint(0, pin.JointModelRevoluteUnaligned(T), pin.SE3(np.eye(3), ab), JOINTS[0])
    m.appendBodyToJoint(j1, inertia, pin.SE3.Identity())
    m.addFrame(pin.Frame("talus", j1, pin.SE3.Identity(), pin.FrameType.BODY))
    j2 = m.addJoint(j1, pin.JointModelRevoluteUnaligned(S), pin.SE3(np.eye(3), bc), JOINTS[1])
    m.appendBodyToJoint(j2, inertia, pin.SE3.Identity())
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
    return " ".join(f"{x:.12g}" for x in v)


def to_urdf(model: PatientModel, name: str = "ankle") -> str:
    """URDF text of the chain (metres, radians); joint limits from a generous anatomical range."""
    T, S, ab, bc, cP = _chain_vectors(model)

    def link(n: str) -> str:
        return (f'  <link name="{n}">\n    <inertial><origin xyz="0 0 0"/><mass value="0.5"/>'
                f'<inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/></inertial>\n  </link>\n')

    def joint(n: str, parent: str, child: str, xyz: np.ndarray, axis: np.ndarray) -> str:
        return (f'  <joint name="{n}" type="revolute">\n    <parent link="{parent}"/><child link="{child}"/>\n'
                f'    <origin xyz="{_xyz(xyz)}" rpy="0 0 0"/>\n    <axis xyz="{_xyz(axis)}"/>\n'
                f'    <limit lower="-1.2" upper="1.2" effort="100" velocity="2"/>\n  </joint>\n')

    return (f'<?xml version="1.0"?>\n<!-- ankle-ocp: two-hinge ankle of a {model.side} foot, rig frame A '
            f'(X anterior, Y up, Z lateral of a right foot). TTJ ({model.theta_z_deg:.4f}, {model.theta_y_deg:.4f}) deg, '
            f'STJ ({model.phi_z_deg:.4f}, {model.phi_y_deg:.4f}) deg. -->\n<robot name="{name}">\n'
            + link("tibia") + link("talus") + link("calcaneus") + link(HEEL_FRAME)
            + joint(JOINTS[0], "tibia", "talus", ab, T)
            + joint(JOINTS[1], "talus", "calcaneus", bc, S)
            + f'  <joint name="heel_fixed" type="fixed">\n    <parent link="calcaneus"/><child link="{HEEL_FRAME}"/>\n'
              f'    <origin xyz="{_xyz(cP)}" rpy="0 0 0"/>\n  </joint>\n</robot>\n')


def load_urdf(path: str | Path) -> pin.Model:
    return pin.buildModelFromUrdf(str(path))
