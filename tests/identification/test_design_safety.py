"""The first design stage cannot force a foot: inside the ROM, and reachable, along its whole path
for at least 99.9 % of the prior; one default ROM for the whole project."""
import math

import numpy as np
import pytest

from ankle_ocp.chain import ChainModel, solve_path
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import DEFAULT_ROM, Rom
from identification.design import design
from identification.fisher import DEFAULT_PRIOR, crb
from identification.path_safety import (PopulationSafety, excess_matrix, population_path_check, sample_patients,
                                        tour_path, upper_bound)
from tests.conftest import run_cli
from trajectories.protocol import Protocol

#: the checking population's seed: neither the design's draws ([0, 0]) nor its own checks ([0, 1 + attempt])
CHECK_SEED = [2026, 17]


def test_one_default_rom_for_design_plan_and_protocol():
    assert Rom() == DEFAULT_ROM == Rom(20, 50, 35, 15)
    assert Protocol.load().rom == DEFAULT_ROM              # the plan's default protocol
    assert Rom.parse(DEFAULT_ROM.text()) == DEFAULT_ROM    # the design's --rom default


def test_clopper_pearson_bound_is_the_rule_of_three_without_failures():
    ub = upper_bound(0, 3000)
    assert (1 - ub) ** 3000 == pytest.approx(0.05)       # exact one-sided 95 % bound
    assert ub == pytest.approx(3 / 3000, rel=0.01) and ub <= 0.001
    assert upper_bound(1, 3000) > 0.001 and upper_bound(4, 10_000) < 0.001 < upper_bound(5, 10_000)


def test_batched_excess_matches_the_scalar_chain():
    """excess_matrix (patients × poses, one batch) agrees with the scalar closed chain walked from neutral."""
    patients = sample_patients(DEFAULT_PRIOR, 6, [3, 3])
    poses = np.array([[0.0, 0.0], [12.0, -8.0], [-20.0, 5.0], [6.0, 14.0], [-3.0, -22.0]])
    rom = DEFAULT_ROM
    M = excess_matrix(patients, poses, rom)
    for i, axes in enumerate(patients):
        m = PatientModel(*axes)
        s_df, s_inv = m.clinical_signs()
        for j, (p, t) in enumerate(poses):
            try:
                q = solve_path(ChainModel.from_patient(m, with_positions=False),
                               np.linspace(0, p, 6)[1:], np.linspace(0, t, 6)[1:])[-1]
            except Exception:
                assert M[i, j] == math.inf
                continue
            df, inv = s_df * q.alpha_deg, s_inv * q.beta_deg
            ref = max(df - rom.df, -df - rom.pf, inv - rom.inv, -inv - rom.ev)
            assert M[i, j] == pytest.approx(ref, abs=1e-9)


@pytest.fixture(scope="module")
def first_stage():
    """The CLI's first stage: 15 s, edge-outward rest model, ROM on every prior point, the population rule."""
    return design(DEFAULT_ROM, RigLimits(), 15.0, encoders=EncoderModel.paper(rest="edge-outward"),
                  safety=PopulationSafety(), refine=False)


def test_first_stage_is_safe_along_the_path_for_the_population(first_stage):
    d, lim = first_stage, RigLimits()
    info = d.info.population_safety
    assert info.established and info.check["upper_bound"] <= 0.001
    patients = sample_patients(DEFAULT_PRIOR, 1000, CHECK_SEED)
    c = population_path_check(d.poses_deg, lim, DEFAULT_ROM, patients)
    print(f"\nfirst stage ({len(d.poses_deg)} poses) on 1000 fresh prior patients along the path "
          f"({c['path_points']} points): {100 * c['inside']:.1f} % inside the ROM, worst excursion "
          f"{c['worst_deg']:.2f} deg, {c['beyond']} beyond, {c['unreachable']} unreachable")
    assert c["inside"] >= 0.999 and c["unreachable"] == 0
    # every pose is reachable for every one of them (the poses are part of the path, checked directly too)
    assert np.isfinite(excess_matrix(patients, d.poses_deg, DEFAULT_ROM)).all()
    # the path checked is the one the rig executes: the moves reach every pose and come back to neutral
    path = tour_path(d.poses_deg, lim, approach="both")
    gap = np.hypot(*(path[None, :, :] - d.poses_deg[:, None, :]).transpose(2, 0, 1)).min(axis=1)
    assert gap.max() < 1e-9 and np.abs(path).max() <= 35
    # and it still tells the nominal patient's axes better than the prior does (the second stage starts from that)
    mu, sd = np.radians(DEFAULT_PRIOR.mean_deg), np.asarray(DEFAULT_PRIOR.sd_deg)
    b = crb(DEFAULT_PRIOR.mean_deg, d.poses_deg, EncoderModel.paper(rest="edge-outward"))  # the design's model
    assert b.ttj_sd_deg < 0.5 * math.hypot(sd[0], math.cos(mu[0]) * sd[1])
    assert b.stj_sd_deg < 0.5 * math.hypot(sd[2], math.cos(mu[2]) * sd[3])



def test_first_stage_that_cannot_be_shown_safe_is_refused(tmp_path, capsys):
    """A ROM too small for any pose to be safe for the sampled population: exit 3, one line, nothing written."""
    out = tmp_path / "p.csv"
    rc, so, se = run_cli(["design", "--rom", "5,5,5,5", "--duration-s", "10", "--no-refine", "--out", out], capsys)
    lines = [l for l in se.strip().splitlines() if l.strip()]
    assert rc == 3 and len(lines) == 1 and "ROM" in lines[0] and "Traceback" not in se, se
    assert not out.exists()
