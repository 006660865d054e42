"""Sequential design from the command line, the vectorised closed chain, left foot, safety criterion."""
import re

import numpy as np
import pytest

from ankle_ocp.model import PatientModel
from ankle_ocp.formats.pattern import parse_pattern
from ankle_ocp.chain import ChainError, ChainModel, solve_chain, solve_chains, solve_path
from ankle_ocp.rom import Rom
from identification.design import design
from identification.path_safety import rom_excess_deg
from identification.fisher import DEFAULT_PRIOR
from ankle_ocp.limits import RigLimits
from tests.conftest import run_cli

TRUTH = (10.0, 79.0, 42.0, 22.0)


def _predicted(so):
    m = re.search(r"predicted axis error .*?: TTJ ([0-9.]+) deg, STJ ([0-9.]+) deg", so)
    return float(m.group(1)), float(m.group(2))


def _solve_pose(chain: ChainModel, psi: float, theta: float) -> np.ndarray | None:
    """(α, β, φ) rad at one pose by scalar continuation along a straight line from neutral (None if unreachable)."""
    data = chain.create_data()
    try:
        for s in np.linspace(0.2, 1.0, 5):
            p = solve_chain(chain, data, psi * s, theta * s)
    except ChainError:
        return None
    if p.conditioning < 0.05:
        return None
    return np.radians([p.alpha_deg, p.beta_deg, p.phi_deg])


def test_batched_chain_matches_the_scalar_one():
    g = np.array([(p, t) for p in np.arange(-33, 34, 5.5) for t in np.arange(-33, 34, 5.5)])
    for axes in [DEFAULT_PRIOR.mean_deg, (7.3, 80, 42, 45), (14.7, 68, 24, 23)]:
        chain = ChainModel.from_patient(PatientModel(*axes), with_positions=False)
        st, ok = solve_chains(chain, g[:, 0], g[:, 1])
        for i, (p, t) in enumerate(g):
            ref = _solve_pose(chain, p, t)
            assert (ref is None) == (not ok[i])
            if ref is not None:
                assert np.allclose(ref, st[i], atol=1e-10)


def test_cli_two_stage_adds_the_first_session(tmp_path, capsys):
    first = tmp_path / "first.csv"
    # --rom-on nominal: a first stage that a 10 s simulated session identifies (the population-safe one is
    # tested in test_design_safety); the point here is the second stage built on the first session
    rc, so, se = run_cli(["design", "--duration-s", "40", "--first-s", "10", "--no-refine", "--rom-on", "nominal",
                          "--out", first], capsys)
    assert rc == 0, se
    assert "stage 1 of 2" in so and "--session" in so and "inside the ROM" in so
    rest_s = float(re.search(r"design --model MODEL.json --session FIRST.csv --duration-s ([0-9.]+)", so).group(1))
    assert 29 < rest_s < 32  # budget minus what the first pattern really takes (at most its 10 s)
    s1 = tmp_path / "s1.csv"
    assert run_cli(["simulate", "--axes", ",".join(map(str, TRUTH)), "--pattern", first, "--out", s1], capsys)[0] == 0
    m1 = tmp_path / "m1.json"
    assert run_cli(["identify", s1, "--out", m1], capsys)[0] == 0
    # without the session: warned, and the bound is that of the new poses only (same measurement
    # model as b, which takes it from the simulated session: uniform)
    rc, so_a, se_a = run_cli(["design", "--model", m1, "--duration-s", rest_s, "--no-refine", "--rest-model",
                              "uniform", "--out", tmp_path / "a.csv"], capsys)
    assert rc == 0 and "--session" in se_a
    rc, so_b, se_b = run_cli(["design", "--model", m1, "--session", s1, "--duration-s", rest_s, "--no-refine",
                              "--out", tmp_path / "b.csv"], capsys)
    assert rc == 0, se_b
    assert "sequential" in so_b and "first session" in (tmp_path / "b.csv").read_text()
    # both follow-ups are printed: stop-and-go identified with the first session, or swept continuously
    assert f"identify {s1} SECOND.csv" in so_b and "--continuous --duration-s" in so_b
    assert "--continuous" in so                                # stage 1 names the continuous option too
    assert "rest_model=uniform" in (tmp_path / "b.csv").read_text()
    (ta, sa), (tb, sb) = _predicted(so_a), _predicted(so_b)
    assert tb < ta and sb < sa  # the first session's information is included
    P = parse_pattern(str(tmp_path / "b.csv"))
    assert rom_excess_deg(TRUTH, P, Rom()) <= 0.5  # within (or at) the truth's ROM
    assert len(P) >= 15                      # ~30 s of stop-and-go poses, each with its 1.5° final step


def test_cli_session_without_model_is_bad_input(tmp_path, capsys):
    rc, so, se = run_cli(["design", "--session", tmp_path / "x.csv", "--out", tmp_path / "p.csv"], capsys)
    assert rc == 2 and "--session" in se


def test_left_foot_design_is_the_mirror_and_respects_the_rom():
    rom = Rom()
    lim = RigLimits(range_deg=((-35, 35), (-30, 25)))  # asymmetric inner gimbal range
    r = design(rom, lim, 15.0, refine=False, side="right")
    left = design(rom, lim.__class__(range_deg=((-35, 35), (-25, 30))), 15.0, refine=False, side="left")
    assert np.allclose(left.poses_deg * [1, -1], r.poses_deg)
    assert left.expected_sd_deg == pytest.approx(r.expected_sd_deg)
    m = PatientModel(*DEFAULT_PRIOR.mean_deg, side="left")
    chain = ChainModel.from_patient(m, with_positions=False)
    q = np.array([[p.alpha_deg, p.beta_deg] for p in solve_path(chain, left.poses_deg[:, 0], left.poses_deg[:, 1])])
    s_df, s_inv = m.clinical_signs()
    df, inv = s_df * q[:, 0], s_inv * q[:, 1]
    assert df.max() <= rom.df + 1e-3 and -df.min() <= rom.pf + 1e-3
    assert inv.max() <= rom.inv + 1e-3 and -inv.min() <= rom.ev + 1e-3
    assert rom_excess_deg(DEFAULT_PRIOR.mean_deg, left.poses_deg, rom, side="left") <= 1e-3


def test_default_safety_keeps_every_prior_point_inside_the_rom():
    rom = Rom()
    d = design(rom, RigLimits(), 15.0, refine=False)
    assert d.info["rom_on"] == "all"
    for axes in [DEFAULT_PRIOR.mean_deg, *DEFAULT_PRIOR.points("cubature")[0]]:
        assert rom_excess_deg(axes, d.poses_deg, rom) <= 1e-3, axes


def test_sequential_edge_model_gives_each_stage_its_own_rest_offsets():
    """With the edge-outward model F₀ carries the first stage's axis information (its δ
    marginalised) and the prior of the second stage's own δ (6×6), as identify fits a δ pair per
    acquisition: the two stages' information adds up to the per-session bound (not that of one
    shared δ: two independent offsets, each with its own prior)."""
    from ankle_ocp.encoders import EncoderModel
    from identification.fisher import AxisPrior, crb, information, joint_information
    from identification.sequential import acquired_information, redesign_for_prior

    enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=0.1)
    done = parse_pattern("grid:12:3")
    new = parse_pattern("grid:18:3") * [1.0, 0.8] + [0.5, 0.5]   # no pose of the first (a revisit counts once)
    prior = AxisPrior(TRUTH, (0.5, 0.5, 0.5, 0.5))
    F0 = acquired_information(prior, done, enc, prior_kind="mean")
    assert F0.shape == (1, 6, 6)
    G = F0[0] + joint_information(TRUTH, new, enc)
    C = np.linalg.inv(G[:4, :4] - G[:4, 4:] @ np.linalg.solve(G[4:, 4:], G[4:, :4]))
    ref = np.linalg.inv(information(TRUTH, done, enc) + information(TRUTH, new, enc))   # each session's δ marginalised
    assert np.allclose(C, ref, rtol=1e-8)
    shared = crb(TRUTH, np.vstack([done, new]), enc)          # one δ for both: another model
    assert not np.allclose(ref, shared.cov_rad2, rtol=1e-3)
    # the redesign runs on it (greedy and the Ipopt refinement with the 6×6 information)
    d = redesign_for_prior(prior, done, 12.0, Rom(), RigLimits(), enc, prior_kind="mean", start_deg=(0.0, 0.0))
    assert d.info["rest"] == "edge-outward" and d.total_s <= 12.0
    b1, b2 = crb(TRUTH, done, enc), crb(TRUTH, np.vstack([done, d.poses_deg]), enc)
    assert b2.ttj_sd_deg < b1.ttj_sd_deg and b2.stj_sd_deg < b1.stj_sd_deg


#: a first estimate on the twin with hidden axes 14,75,38,26 (``ankle-ocp session`` at its defaults):
#: its prior (sd inflated as prior_from_model does) and the 9 poses of the first, population-safe pattern
FIRST_PRIOR = ((13.417, 75.566, 36.786, 30.351), (1.666, 2.278, 3.808, 16.258))
FIRST_POSES = [(-1.5, 1.5), (-4.5, 3.0), (-5.5, 2.75), (-8.25, 1.5), (-11.5, 3.0), (9.0, -4.5), (7.5, -4.5),
               (1.5, -3.0), (0.0, -3.0)]


def _second_stage(budget_s: float, refine: bool):
    from ankle_ocp.encoders import EncoderModel
    from identification.fisher import AxisPrior
    from identification.sequential import redesign_for_prior
    return redesign_for_prior(AxisPrior(*FIRST_PRIOR), np.array(FIRST_POSES), budget_s, Rom(), RigLimits(),
                              EncoderModel.paper(rest="edge-outward"), refine=refine)


@pytest.mark.parametrize("budget_s,refine", [(20.0, False), (10.0, True)])
def test_sequential_design_keeps_the_path_reachable_for_every_prior_point(budget_s, refine):
    """A second stage whose naive poses some point of the estimate's prior cannot follow along the path
    (the first design's ``inf``) is designed again with the poses kept from the edge of reach, until
    every prior point follows the whole path inside the ROM."""
    from identification.design import prior_set
    from identification.design_options import PATH_ROM_TOL_DEG
    from identification.fisher import AxisPrior
    from identification.path_safety import path_rom_excess_deg
    d = _second_stage(budget_s, refine)
    tries = d.info["path_attempts"]
    assert any(t["path_excess_deg"] == np.inf for t in tries), tries     # the naive design was unreachable
    assert tries[-1]["min_conditioning"] >= 0.05, tries
    pts, _ = prior_set(AxisPrior(*FIRST_PRIOR), "cubature+mean")
    excess = path_rom_excess_deg(d.poses_deg, RigLimits(), Rom(), pts, start_deg=FIRST_POSES[-1], approach="both")
    assert np.isfinite(excess) and excess <= PATH_ROM_TOL_DEG, excess
    assert d.info["path_rom_excess_deg"] == pytest.approx(excess)
    assert len(d.poses_deg) >= 4 and d.total_s <= budget_s + 1e-9


def test_sequential_design_that_cannot_be_made_reachable_is_refused(monkeypatch):
    """Out of designs while a prior point still cannot follow the path: a SolverFailure naming why, no pattern."""
    from ankle_ocp.errors import SolverFailure
    from identification import design as design_module
    monkeypatch.setattr(design_module, "PATH_ROM_ATTEMPTS", 2)           # the second design is still unreachable
    with pytest.raises(SolverFailure, match="every point of the estimate's prior can follow"):
        _second_stage(20.0, False)
