"""Property test: identify finds the global optimum over the whole anatomical range.

Axis sets are drawn over the observed ranges (STJ: Isman & Inman 1969, inclination 20.5-68.5 deg,
medial deviation 4-47 deg; TTJ: the design prior's mean ± 3 sd, θz 7.3 ± 3.7 and θy 80 ± 6 deg),
each widened by a 5 deg margin, for both feet, on the paper's pattern and on small grids, with
reading noise. Every session whose information determines the axes (judged at the reference
optimum) must be identified, no refusal, and each axis must be within 1.2× (+0.01 deg) of the
error of a reference fit: scipy least squares on the same whitened residual from the truth and
four spread starts, the best kept. The reference lives here, not in the product.
"""
import numpy as np
import pytest
import scipy.optimize

from ankle_ocp import kinematics as kin
from ankle_ocp.chain import ChainError, initial_joint_angles
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.errors import Degenerate
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.model import PatientModel, axis_angle_between_deg
from ankle_ocp.simulate import simulate_session
from identification import information as info
from identification.fit import MAX_AXIS_SD_DEG, rig_frame_angles, identify
from identification.nlp import pack_parameters
from identification.residuals import sample_residual_jacobians

RANGES_DEG = ((7.3 - 3 * 3.7 - 5, 7.3 + 3 * 3.7 + 5), (80 - 18 - 5, 80 + 18 + 5), (20.5 - 5, 68.5 + 5), (4 - 5, 47 + 5))
PATTERNS = ("paper", "grid:15:4", "grid:12:3")
REFERENCE_STARTS_DEG = ((0, 70, 30, 5), (20, 90, 55, 35), (0, 90, 55, 5), (20, 70, 30, 35))
SESSIONS = 200
ENC = EncoderModel.paper(noise_deg=0.05)


def _reference(session, side: str, truth: PatientModel):
    """Best of scipy least squares from the truth and four spread starts; (axes rad, sd TTJ, sd STJ)."""
    n = session.n
    meas_deg = np.column_stack([session.psi_deg, session.theta_deg, session.phi_deg])
    sigma = np.radians(ENC.sigma_deg())
    p = pack_parameters(np.radians(meas_deg), sigma, None, 0.05, 75.0, "ml")
    D = np.asarray(p[6 * n + 5:]).reshape(n, 21).T[:18]
    F = sample_residual_jacobians("ml", False).map(n, "serial")

    def ev(x):
        r, Js, Jq = F(x[:4], x[4:].reshape(n, 2).T, D, 1.0)
        return np.asarray(r).T.ravel(), np.asarray(Js).reshape(3, n, 4).transpose(1, 0, 2), \
            np.asarray(Jq).reshape(3, n, 2).transpose(1, 0, 2)

    def jac(x):
        _, Js, Jq = ev(x)
        J = np.zeros((3 * n, 4 + 2 * n))
        for i in range(n):
            J[3 * i:3 * i + 3, :4] = Js[i]
            J[3 * i:3 * i + 3, 4 + 2 * i:6 + 2 * i] = Jq[i]
        return J

    truth_rig = np.array([*rig_frame_angles((truth.theta_z_deg, truth.theta_y_deg, truth.phi_z_deg,
                                               truth.phi_y_deg), side)])
    best = None
    for ax0 in [truth_rig] + [rig_frame_angles(s, side) for s in REFERENCE_STARTS_DEG]:
        x0 = np.concatenate([ax0, initial_joint_angles(ax0, meas_deg).ravel()])
        r = scipy.optimize.least_squares(lambda x: ev(x)[0], x0, jac=jac, method="trf", x_scale="jac",
                                         xtol=1e-12, ftol=1e-12, gtol=1e-10, max_nfev=300)
        if best is None or r.cost < best.cost:
            best = r
    J = best.jac
    H = J.T @ J
    cov = np.linalg.pinv(H)[:4, :4] * max(1.0, 2 * best.cost / max(n - 4, 1))
    x = best.x
    return x, info.axis_uncertainty((x[0], x[1]), cov[:2, :2]).sd_deg, info.axis_uncertainty((x[2], x[3]), cov[2:, 2:]).sd_deg


def test_identify_over_the_anatomical_range():
    rng = np.random.default_rng(2023)
    counts = {"sessions": 0, "unreachable": 0, "undetermined": 0, "refused": 0}
    worst = 0.0
    failures = []
    while counts["sessions"] < SESSIONS:
        axes = [float(rng.uniform(lo, hi)) for lo, hi in RANGES_DEG]
        side = "left" if rng.random() < 0.5 else "right"
        pattern = PATTERNS[counts["sessions"] % len(PATTERNS)]
        truth = PatientModel(*axes, side=side)
        try:
            session, _ = simulate_session(truth, parse_pattern(pattern), ENC, seed=int(rng.integers(1 << 30)))
        except ChainError:  # this patient cannot reach the pattern's poses: no such session exists
            counts["unreachable"] += 1
            continue
        counts["sessions"] += 1
        x_ref, sd_t, sd_s = _reference(session, side, truth)
        e_ref = (axis_angle_between_deg(kin.axis_from_angles(x_ref[0], x_ref[1]), truth.ttj_axis_rig()),
                 axis_angle_between_deg(kin.axis_from_angles(x_ref[2], x_ref[3]), truth.stj_axis_rig()))
        determined = max(sd_t, sd_s) < 0.8 * MAX_AXIS_SD_DEG
        if not determined:
            counts["undetermined"] += 1
        try:
            res = identify(session, ENC, side=side)
        except Degenerate as exc:
            if determined:
                counts["refused"] += 1
                failures.append((axes, side, pattern, f"refused: {exc}"))
            continue
        e = (axis_angle_between_deg(res.model.ttj_axis(), truth.ttj_axis()),
             axis_angle_between_deg(res.model.stj_axis(), truth.stj_axis()))
        for a, b in zip(e, e_ref):
            if a > 1.2 * b + 0.01:
                failures.append((axes, side, pattern, f"error {a:.3f} deg vs reference {b:.3f} deg"))
            if b > 0.05:
                worst = max(worst, a / b)
        assert res.model.extra["fit"]["converged"]
    print(f"\nanatomy property: {counts}, worst error ratio to the reference {worst:.3f}")
    assert not failures, failures[:5]


def test_a_session_beyond_the_memory_bound_is_refused_up_front(tmp_path, monkeypatch, capsys):
    from ankle_ocp.app.pipeline import identifications
    from tests.conftest import run_cli
    monkeypatch.setattr(identifications, "MAX_SESSION_ROWS", 100)
    path = tmp_path / "big.csv"
    path.write_text("psi_deg,theta_deg,phi_deg\n" + "1.000000,2.000000,3.000000\n" * 5000)
    rc, out, err = run_cli(["identify", path, "--out", tmp_path / "m.json"], capsys)
    assert rc == 2 and str(path) in err and "100 rows" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "m.json").exists()


def test_of_two_minima_the_rows_cannot_tell_apart_the_search_takes_the_anatomical_one():
    """A run log moves one joint at a time from neutral, which the TTJ and STJ swapped fit about as well
    (the twin's run log of tests/identification/test_combined.py once gave the swap at an objective of
    117.9 and the right order at 118.5, with 95 % cones of 0.5 deg): within TIE_CHI2 the minimum nearest
    the nominal axes wins; a clearly lower objective still wins whatever its axes."""
    from identification.fit import TIE_CHI2, pick_minimum
    for side in ("right", "left"):
        right = rig_frame_angles((12.0, 75.0, 38.0, 26.0), side)
        swapped = rig_frame_angles((38.0, 26.0, 12.0, 75.0), side)
        found = [(swapped, 117.9, "Solve_Succeeded"), (right, 118.5, "Solve_Succeeded")]
        assert pick_minimum(found, side)[0] is right
        found = [(swapped, 117.9, "Solve_Succeeded"), (right, 117.9 + TIE_CHI2 + 0.1, "Solve_Succeeded")]
        assert pick_minimum(found, side)[0] is swapped
