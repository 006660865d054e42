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

#: the design these tests are about: the paper's (uniform) encoders, no population rule
UNGUARDED = dict(encoders=None, safety=None)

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
    r = design(rom, lim, 15.0, refine=False, side="right", **UNGUARDED)
    left = design(rom, lim.__class__(range_deg=((-35, 35), (-25, 30))), 15.0, refine=False, side="left", **UNGUARDED)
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
    d = design(rom, RigLimits(), 15.0, refine=False, **UNGUARDED)
    assert d.info.rom_on == "all"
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
    assert d.info.rest == "edge-outward" and d.total_s <= 12.0
    b1, b2 = crb(TRUTH, done, enc), crb(TRUTH, np.vstack([done, d.poses_deg]), enc)
    assert b2.ttj_sd_deg < b1.ttj_sd_deg and b2.stj_sd_deg < b1.stj_sd_deg


#: a first estimate on the twin with hidden axes 14,75,38,26 (``ankle-ocp session`` at its defaults):
#: its prior (sd inflated as prior_from_model does) and the 9 poses of the first, population-safe pattern
FIRST_PRIOR = ((13.417, 75.566, 36.786, 30.351), (1.666, 2.278, 3.808, 16.258))
FIRST_POSES = [(-1.5, 1.5), (-4.5, 3.0), (-5.5, 2.75), (-8.25, 1.5), (-11.5, 3.0), (9.0, -4.5), (7.5, -4.5),
               (1.5, -3.0), (0.0, -3.0)]


def _second_stage(budget_s: float, refine: bool, safe: bool = True):
    from ankle_ocp.encoders import EncoderModel
    from identification.fisher import AxisPrior
    from identification.sequential import redesign_for_prior
    return redesign_for_prior(AxisPrior(*FIRST_PRIOR), np.array(FIRST_POSES), budget_s, Rom(), RigLimits(),
                              EncoderModel.paper(rest="edge-outward"), refine=refine, safe=safe)


@pytest.mark.parametrize("budget_s,refine", [(20.0, False), (10.0, True)])
def test_sequential_design_keeps_the_path_reachable_for_every_prior_point(budget_s, refine):
    """Without the population rule (``safe=False``, as with ``--rom-on nominal``), a second stage whose
    naive poses some point of the estimate's prior cannot follow along the path (the first design's
    ``inf``) is designed again with the poses kept from the edge of reach, until every prior point
    follows the whole path inside the ROM."""
    from identification.design import prior_set
    from identification.design_options import PATH_ROM_TOL_DEG
    from identification.fisher import AxisPrior
    from identification.path_safety import path_rom_excess_deg
    d = _second_stage(budget_s, refine, safe=False)
    tries = d.info.path_attempts
    assert any(t["path_excess_deg"] == np.inf for t in tries), tries     # the naive design was unreachable
    assert tries[-1]["min_conditioning"] >= 0.05, tries
    pts, _ = prior_set(AxisPrior(*FIRST_PRIOR), "cubature+mean")
    excess = path_rom_excess_deg(d.poses_deg, RigLimits(), Rom(), pts, start_deg=FIRST_POSES[-1], approach="both")
    assert np.isfinite(excess) and excess <= PATH_ROM_TOL_DEG, excess
    assert d.info.path_rom_excess_deg == pytest.approx(excess)
    assert len(d.poses_deg) >= 4 and d.total_s <= budget_s + 1e-9


def test_sequential_design_that_cannot_be_made_reachable_is_refused(monkeypatch):
    """Out of designs while a prior point still cannot follow the path: a SolverFailure naming why, no pattern."""
    from ankle_ocp.errors import SolverFailure
    from identification import design as design_module
    monkeypatch.setattr(design_module, "PATH_ROM_ATTEMPTS", 2)           # the second design is still unreachable
    with pytest.raises(SolverFailure, match="every point of the estimate's prior can follow"):
        _second_stage(20.0, False, safe=False)


#: the patients a test checks the second stage on: a stream the design never drew from (it uses seed 1)
FRESH_SEED = [2026, 99]


def _fresh_path_figures(poses, n=1000):
    """(% safe, number beyond the ROM by more than PATH_ROM_TOL_DEG, number unreachable, worst excursion)
    of ``n`` fresh patients the estimate allows, along the whole path (sweep and stop-and-go route)."""
    from identification.design_options import PATH_ROM_TOL_DEG
    from identification.fisher import AxisPrior
    from identification.path_safety import joint_excess_deg, sample_patients, tour_path
    from identification.sequential import estimate_population
    patients = sample_patients(estimate_population(AxisPrior(*FIRST_PRIOR)), n, FRESH_SEED)
    ex = joint_excess_deg(patients, tour_path(poses, RigLimits(), FIRST_POSES[-1], approach="both"), Rom())
    unreachable = int(np.sum(~np.isfinite(ex)))
    beyond = int(np.sum(np.isfinite(ex) & (ex > PATH_ROM_TOL_DEG)))
    worst = float(ex[np.isfinite(ex)].max())
    return 100.0 * (n - beyond - unreachable) / n, beyond, unreachable, worst


def test_second_stage_is_safe_along_the_path_for_the_patients_the_estimate_allows():
    """The second stage imposes the first stage's population rule over the estimate (mean = estimate,
    inflated sd, times the anatomy prior): on 1,000 patients drawn afresh from it, the path stays
    within PATH_ROM_TOL_DEG of the ROM and reachable for >= 99.9 %; the rule's own check (10,000
    others) bounds the unsafe fraction at <= 0.1 %."""
    d = _second_stage(20.0, False)
    info = d.info.population_safety
    assert info.established and info.check["upper_bound"] <= 0.001, info
    assert info.check["n"] == 10000 and info.population == "the patients the estimate allows"
    safe, beyond, unreachable, worst = _fresh_path_figures(d.poses_deg)
    print(f"\nsecond stage ({len(d.poses_deg)} poses, population rule) on 1000 fresh patients the estimate allows: "
          f"{safe:.1f} % safe along the path, {beyond} beyond the ROM, {unreachable} unreachable, "
          f"worst excursion {worst:.2f} deg")
    assert safe >= 99.9 and len(d.poses_deg) >= 4 and d.total_s <= 20.0 + 1e-9


def test_the_estimates_prior_alone_holds_patients_no_pattern_can_move():
    """Why the rule's population is the estimate times the anatomy prior: after the default 15 s first
    stage φy is known to 8° (sd 16° once inflated, wider than the anatomy's 11°), and of the estimate's
    prior alone more than 1 % cannot follow even a 1.5° move from neutral (the closed chain has no
    solution there): no pattern could be safe for 99.9 % of it. Times the anatomy prior, almost none."""
    from identification.fisher import AxisPrior
    from identification.path_safety import joint_excess_deg, sample_patients
    from identification.sequential import estimate_population
    near = np.array([[1.5, 0.0], [0.0, 1.5], [-1.5, 0.0], [0.0, -1.5]])
    prior = AxisPrior(*FIRST_PRIOR)
    alone = np.isinf(joint_excess_deg(sample_patients(prior, 2000, FRESH_SEED), near, Rom())).mean()
    both = estimate_population(prior)
    held = np.isinf(joint_excess_deg(sample_patients(both, 2000, FRESH_SEED), near, Rom())).mean()
    print(f"\ncannot follow a 1.5 deg move from neutral: {100 * alone:.2f} % of the estimate's prior, "
          f"{100 * held:.2f} % of it times the anatomy prior "
          f"(phi_y sd {prior.sd_deg[3]:.1f} -> {both.sd_deg[3]:.1f} deg)")
    assert alone > 0.01 and held < 0.001
    assert both.sd_deg[3] < min(prior.sd_deg[3], DEFAULT_PRIOR.sd_deg[3])      # narrower than either
    assert min(prior.mean_deg[3], DEFAULT_PRIOR.mean_deg[3]) < both.mean_deg[3] < max(prior.mean_deg[3],
                                                                                      DEFAULT_PRIOR.mean_deg[3])


def test_second_stage_not_shown_safe_is_refused_and_nothing_written(tmp_path, capsys, monkeypatch):
    """``design --model``: when the fresh patients cannot bound the unsafe fraction at 0.1 % (here:
    500 per check, whose bound is 0.6 % even without a failure, and one design), exit 3, one line,
    no pattern."""
    from identification import design as design_module
    from identification import sequential
    monkeypatch.setattr(sequential, "ESTIMATE_CHECK_PATIENTS", 500)
    monkeypatch.setattr(design_module, "SAFETY_ATTEMPTS", 1)
    mean, sd = FIRST_PRIOR
    model = tmp_path / "m.json"
    PatientModel(*mean, extra={"covariance_axes_deg2": np.diag(np.square(np.asarray(sd) / 2)).tolist()}).save(model)
    out = tmp_path / "p2.csv"
    rc, so, se = run_cli(["design", "--model", model, "--duration-s", "20", "--no-refine", "--out", out], capsys)
    lines = [ln for ln in se.strip().splitlines() if ln.strip()]
    assert rc == 3 and len(lines) == 1 and "Traceback" not in se, se
    assert "shown safe for 99.9 % of the patients the estimate allows" in lines[0] and "nothing written" in lines[0]
    assert not out.exists()


def test_second_stage_from_a_pose_beyond_the_rom_is_refused_at_once():
    """With the population rule, a tour that would start where the ROM is already passed for some of the
    sampled patients (a first stage ending on the mean patient's ROM edge, ``--start-from last``) is
    refused before any design: no pull-in can bring its start inside."""
    from ankle_ocp.errors import SolverFailure
    from identification.fisher import AxisPrior
    from identification.sequential import redesign_for_prior
    with pytest.raises(SolverFailure, match=r"starts at \(-27.00, -6.00\) deg, beyond the ROM or out of reach for"):
        redesign_for_prior(AxisPrior(*FIRST_PRIOR), np.array(FIRST_POSES), 20.0, Rom(20, 40, 30, 15), RigLimits(),
                           start_deg=(-27.0, -6.0), refine=False)
