"""The kinematics against the reference values, CasADi against numpy, and against pinocchio."""
import casadi as ca
import numpy as np
import pytest

from ankle_ocp import kinematics as kin
from ankle_ocp import pinocchio_model as pm
from ankle_ocp.model import DEFAULT_POSITIONS, PatientModel
from ankle_ocp.chain import ChainError, ChainModel, solve_chain, solve_path
from tests.conftest import run_cli

D = np.radians
REFERENCE = [  # psi, theta -> phi, alpha, beta, heel (reference-values.md)
    (-10, -10, -8.7421, 14.7154, -17.7063, (-15.094, 2.311, 6.547)),
    (-10, 10, 10.6629, 5.3908, 13.7476, (-10.424, 1.486, -8.322)),
    (10, -10, -8.9721, -7.6879, -11.9236, (11.566, 1.618, 8.614)),
    (10, 10, 11.7462, -17.4982, 20.6229, (16.370, 2.703, -5.886)),
    (5, 0, 0.1378, -5.6331, 1.5969, (6.764, 0.312, 0.578)),
    (0, -5, -4.7131, 2.0017, -7.6832, (-1.014, 0.189, 3.728)),
]


def test_axis_vectors_match_reference():
    assert np.allclose(kin.axis_from_angles(D(10), D(79)), [0.187910, 0.173648, -0.966714], atol=1e-6)
    assert np.allclose(kin.axis_from_angles(D(42), D(22)), [0.689032, 0.669131, -0.278387], atol=1e-6)


@pytest.mark.parametrize("psi,theta,phi,alpha,beta,heel", REFERENCE)
def test_closed_chain_reference_values(paper_model, psi, theta, phi, alpha, beta, heel):
    chain = ChainModel.from_patient(paper_model)
    pose = solve_chain(chain, chain.create_data(), psi, theta)
    assert pose.phi_deg == pytest.approx(phi, abs=1e-4)
    assert pose.alpha_deg == pytest.approx(alpha, abs=1e-4)
    assert pose.beta_deg == pytest.approx(beta, abs=1e-4)
    assert np.allclose(pose.heel_mm, heel, atol=1e-3)
    # and the chain really closes: foot orientation = platform orientation
    R_foot = paper_model.foot_rotation(D(pose.alpha_deg), D(pose.beta_deg))
    R_plat = kin.platform_rotation(D(psi), D(theta), D(pose.phi_deg))
    assert np.abs(R_foot - R_plat).max() < 1e-12


def test_casadi_and_numpy_evaluate_the_same_formulas(rng):
    f_rot = kin.casadi_function("foot_rotation")
    f_heel = kin.casadi_function("heel_position")
    for _ in range(50):
        tz, ty, pz, py = rng.uniform(-1.5, 1.5, 4)
        a, b = rng.uniform(-1, 1, 2)
        ab, bc, cP = rng.normal(0, 50, (3, 3))
        T, S = kin.axis_from_angles(tz, ty), kin.axis_from_angles(pz, py)
        assert np.abs(np.array(f_rot(tz, ty, pz, py, a, b)) - kin.foot_rotation(T, S, a, b)).max() < 1e-13
        assert np.abs(np.array(f_heel(tz, ty, pz, py, a, b, ab, bc, cP)).ravel()
                      - kin.heel_position(T, S, a, b, ab, bc, cP)).max() < 1e-10


def test_rotations_are_proper_and_decompose(rng):
    for _ in range(100):
        psi, theta, phi = rng.uniform(-1.4, 1.4, 3)
        R = kin.platform_rotation(psi, theta, phi)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(kin.zxy_angles(R), (psi, theta, phi), atol=1e-10)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        Ra = kin.rot_axis(u, theta)
        assert np.allclose(Ra @ u, u) and np.trace(Ra) == pytest.approx(1 + 2 * np.cos(theta))


def test_symbolic_rotation_is_casadi_expression():
    a = ca.SX.sym("a")
    R = kin.rot_axis([0.0, 0.0, 1.0], a)
    assert isinstance(R, ca.SX) and R.shape == (3, 3)
    assert np.allclose(np.array(ca.Function("f", [a], [R])(0.3)), kin.rot_z(0.3))


@pytest.mark.parametrize("side", ["right", "left"])
def test_pinocchio_agrees_over_random_poses(rng, side):
    for axes in [(10, 79, 42, 22), (25, 70, 25, 5), (-5, 95, 50, 35)]:
        model = PatientModel(*axes, side=side, positions=DEFAULT_POSITIONS)
        pmodel = pm.build_model(model)
        for _ in range(200):
            a, b = rng.uniform(-1.0, 1.0, 2)
            R, P = pm.foot_pose(pmodel, a, b)
            assert np.abs(R - model.foot_rotation(a, b)).max() < 1e-9
            assert np.abs(P - model.heel_position(a, b)).max() < 1e-9


def test_pinocchio_heel_jacobian_matches_finite_differences(paper_model):
    pmodel = pm.build_model(paper_model)
    J = pm.heel_jacobian(pmodel, 0.2, -0.1)
    h = 1e-6
    for k in range(2):
        dq = np.zeros(2)
        dq[k] = h
        fd = (paper_model.heel_position(*(np.array([0.2, -0.1]) + dq)) - paper_model.heel_position(*(np.array([0.2, -0.1]) - dq))) / (2 * h)
        assert np.allclose(J[:3, k] * 1000.0, fd, atol=1e-5)


def test_export_urdf_round_trip(tmp_path, capsys, paper_model, rng):
    model = PatientModel(12.0, 75.0, 38.0, 26.0, positions=DEFAULT_POSITIONS)
    model.save(tmp_path / "m.json")
    rc, out, err = run_cli(["export-urdf", tmp_path / "m.json", "--out", tmp_path / "m.urdf"], capsys)
    assert rc == 0, err
    loaded = pm.load_urdf(tmp_path / "m.urdf")
    assert loaded.nq == 2
    for _ in range(50):
        a, b = rng.uniform(-1, 1, 2)
        R, P = pm.foot_pose(loaded, a, b)
        assert np.abs(R - model.foot_rotation(a, b)).max() < 1e-9
        assert np.abs(P - model.heel_position(a, b)).max() < 1e-8
    rc, out, err = run_cli(["export-urdf", tmp_path / "m.json", "--out", tmp_path / "m.urdf"], capsys)
    assert rc == 2 and "--force" in err


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("axes", [(10, 79, 42, 22), (25, 70, 25, 5)])
def test_clinical_sign_conventions(side, axes):
    """Dorsiflexion raises the toes; inversion turns the sole medially; for both feet."""
    model = PatientModel(*axes, side=side)
    toe = np.array([100.0, 0.0, 0.0])
    medial = np.array([0.0, 0.0, -1.0 if side == "right" else 1.0])
    a, b = model.joint_from_clinical(10.0, 0.0)
    assert (model.foot_rotation(np.radians(a), np.radians(b)) @ toe)[1] > 10.0  # toes up
    a, b = model.joint_from_clinical(-10.0, 0.0)
    assert (model.foot_rotation(np.radians(a), np.radians(b)) @ toe)[1] < -10.0  # plantarflexion: toes down
    a, b = model.joint_from_clinical(0.0, 10.0)
    sole = model.foot_rotation(np.radians(a), np.radians(b)) @ np.array([0.0, -1.0, 0.0])
    assert sole @ medial > 0.05  # inversion: the sole faces medially
    a, b = model.joint_from_clinical(0.0, -10.0)
    sole = model.foot_rotation(np.radians(a), np.radians(b)) @ np.array([0.0, -1.0, 0.0])
    assert sole @ medial < -0.05


def test_left_foot_is_the_mirror_image():
    right = PatientModel(10, 79, 42, 22, side="right")
    left = PatientModel(10, 79, 42, 22, side="left")
    M = kin.MIRROR_Z
    for a, b in [(0.2, -0.1), (-0.3, 0.25)]:
        a_r, b_r = right.joint_from_clinical(np.degrees(a), np.degrees(b))
        a_l, b_l = left.joint_from_clinical(np.degrees(a), np.degrees(b))
        Rr = right.foot_rotation(np.radians(a_r), np.radians(b_r))
        Rl = left.foot_rotation(np.radians(a_l), np.radians(b_l))
        assert np.allclose(M @ Rr @ M, Rl, atol=1e-12)


def test_chain_reports_unreachable_and_singular():
    chain = ChainModel(kin.axis_from_angles(D(10), D(79)), kin.axis_from_angles(D(42), D(22)))
    with pytest.raises(ChainError, match="no ankle pose"):
        solve_chain(chain, chain.create_data(), 0.0, 89.0)  # foot long axis cannot point that way with these axes
    with pytest.raises(ChainError, match="parallel"):
        ChainModel(np.array([0, 0, 1.0]), np.array([0, 0, -1.0]))


def test_chain_continuation_follows_one_branch(paper_model):
    chain = ChainModel.from_patient(paper_model)
    path = np.linspace(0, 15, 61)
    poses = solve_path(chain, path, 0.5 * path)
    alphas = np.array([p.alpha_deg for p in poses])
    assert np.max(np.abs(np.diff(alphas))) < 1.0  # smooth, no branch jump
    assert abs(alphas[0]) < 1e-9
