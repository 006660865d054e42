"""Paced mode: the minimum-jerk QP's answer is its optimum (KKT-verified, and equal to an
independent dense solve), it keeps every constraint, the example protocol plans within the rig's
limits, and a too-short period reports a minimum that is feasible while 0.95× of it is not."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ankle_ocp.app.cli import main
from ankle_ocp.errors import SolverFailure
from ankle_ocp.model import PatientModel
from ankle_ocp import checks
from trajectories import paced, planner
from ankle_ocp.limits import RigLimits
from trajectories.paced import RepSpec, layout, minimum_period, solve_rep, solve_rep_detailed
from ankle_ocp.formats.plan import read_plan, summary_path

L = RigLimits()
DT = L.dt
#: the planner's specs for examples/protocol_paced.toml and the textbook model (10, 79, 42, 22)
DFPF = RepSpec((1.0, 0.0), 1.0, 0.006653333333332398)
CIRC = RepSpec((1.0,), 0.0, 0.0018063104464409727)
SHORT_CIRC = """rest_s = 1
[rom_deg]
df = 20
pf = 50
inv = 35
ev = 15
[[exercise]]
kind = "circumduction"
df_deg = 10
pf_deg = 15
inv_deg = 15
ev_deg = 10
reps = 1
max_speed_dps = 15
period_s = 5
"""


def plan(tmp_path, protocol) -> int:
    PatientModel(10, 79, 42, 22).save(tmp_path / "m.json")
    return main(["plan", str(tmp_path / "m.json"), "--protocol", str(protocol), "--out", str(tmp_path / "p.csv"),
                 "--quiet", "--force"])


def test_example_protocol_plans_within_limits(tmp_path):
    assert plan(tmp_path, "examples/protocol_paced.toml") == 0
    p = read_plan(tmp_path / "p.csv", L, tol=0.01)
    s = json.loads(summary_path(tmp_path / "p.csv").read_text())
    assert [e["mode"] for e in s["exercises"]] == ["paced", "paced"]
    for label, period, reps in (("dfpf[1]", 8.0, 5), ("circumduction[2]", 10.0, 3)):
        for r in range(1, reps + 1):
            n = sum(seg == f"{label}:rep{r}" for seg in p.segment)
            assert n * DT == pytest.approx(period, abs=1e-9)
        rows = np.array([seg.startswith(f"{label}:rep") for seg in p.segment])
        pk = checks.peaks(p.gimbal[rows], L, pad_rest=False)
        assert pk.worst <= 1.0 and pk.jerk.max() < 0.5  # a QP answer off its optimum shows as jerk
    assert checks.peaks(p.gimbal, L).worst <= 1.0


def test_too_short_period_reports_a_feasible_minimum(tmp_path, monkeypatch, capsys):
    seen = {}

    def spy(feasible, start_s, dt, *args, **kwargs):
        seen["feasible"], seen["best"] = feasible, minimum_period(feasible, start_s, dt, *args, **kwargs)
        return seen["best"]

    monkeypatch.setattr(planner, "minimum_period", spy)
    (tmp_path / "short.toml").write_text(SHORT_CIRC)
    assert plan(tmp_path, tmp_path / "short.toml") == 2
    best = seen["best"]
    err = capsys.readouterr().err
    assert "exercise[1].period_s: 5 s is too short" in err and f"minimum feasible ≈ {best:g} s" in err
    assert 5.0 < best < 10.0            # examples/protocol_paced.toml plans this exercise at 10 s
    assert seen["feasible"](best)       # the planner's own check, as for a protocol's period_s
    assert not seen["feasible"](0.95 * best)
    assert seen["feasible"](best + 0.5)


def test_minimum_period_monotone_and_not():
    calls = []

    def threshold(p):
        calls.append(p)
        return round(p / DT) >= 637

    best = minimum_period(threshold, 5.0, DT)
    assert 6.37 <= best < 6.37 + 0.05 and threshold(best) and not threshold(0.95 * best)
    assert len(calls) < 15
    # feasible again just below the first answer (an island at 6.60–6.70 s): the answer must move below
    island = lambda p: round(p / DT) >= 700 or 660 <= round(p / DT) <= 670  # noqa: E731
    best = minimum_period(island, 5.0, DT)
    assert island(best) and not island(0.95 * best) and best < 6.71


def test_qp_answer_is_the_optimum_of_a_small_instance():
    """Against a dense KKT solve in the samples themselves, with the speed-cap rows that bind:
    its multipliers are ≥ 0 and it keeps every other constraint, so it is the optimum."""
    spec, period = RepSpec((1.0, 0.0), 0.05, 0.05), 0.7
    sol = solve_rep_detailed(spec, period, DT)
    assert all(sol.kkt[k] <= paced.KKT_TOL[k] for k in paced.KKT_TOL)
    x = sol.x
    n, _, fixed = layout(spec, period, DT)
    D1, D3 = np.diff(np.eye(n), 1, axis=0), np.diff(np.eye(n), 3, axis=0)
    step = D1 @ x
    up, down = step >= spec.max_step * (1 - 1e-8), step <= -spec.max_step * (1 - 1e-8)
    assert up.sum() >= 3 and down.sum() >= 3  # the cap binds on both strokes
    idx = sorted(fixed)
    G = np.vstack([np.eye(n)[idx], D1[up], -D1[down]])
    g = np.concatenate([[fixed[i] for i in idx], np.full(up.sum() + down.sum(), spec.max_step)])
    K = np.block([[D3.T @ D3, G.T], [G, np.zeros((len(G), len(G)))]])
    dense = np.linalg.solve(K, np.concatenate([np.zeros(n), g]))
    xd, lam = dense[:n], dense[n + len(idx):]
    assert lam.min() >= -1e-9 * lam.max()
    assert np.abs(D1 @ xd).max() <= spec.max_step * (1 + 1e-12) and xd.min() >= -1e-12 and xd.max() <= 1 + 1e-12
    assert np.abs(x - xd).max() < 1e-9
    assert np.abs(np.diff(x - xd, 3)).max() < 1e-6 * np.abs(np.diff(xd, 3)).max()


def test_kkt_residual_is_small_and_catches_a_non_optimum():
    sol = solve_rep_detailed(CIRC, 10.0, DT)
    qp, z, y = sol.qp, sol.z, sol.y
    assert qp.kkt(z, y) == sol.kkt
    assert all(sol.kkt[k] <= paced.KKT_TOL[k] / 100 for k in paced.KKT_TOL)
    u = qp.u_slice
    bumped = z.copy()
    bumped[u.start + 500] += 1e-5                                  # one jerk value off its difference equation
    assert qp.kkt(bumped, y)["primal"] > paced.KKT_TOL["primal"]
    rough = z.copy()                                               # samples off by 1e-6, as ADMM leaves them
    rough[:len(qp.free)] += 1e-6 * np.random.default_rng(0).standard_normal(len(qp.free))
    assert qp.kkt(rough, y)["jerk"] > 100 * paced.KKT_TOL["jerk"]
    assert qp.kkt(z, 1.01 * y)["dual"] > paced.KKT_TOL["dual"]    # multipliers off the gradient


def qp_x(qp):
    z, *_ = paced.solve_qp(qp)
    return qp.x_of(z)


@pytest.mark.parametrize("spec, period, bounds", [
    (DFPF, 8.0, False),
    (CIRC, 10.0, False),
    (CIRC, 6.0, False),                          # speed cap binding over most of the stroke
    (RepSpec((0.9, 1.0), 0.0, 0.01), 4.0, True),  # would overshoot x = 1 without the bound
    (RepSpec((1.0,), 0.0, 0.01), 1.05, False),   # just reachable: steps at the cap almost throughout
])
def test_solution_keeps_every_constraint(spec, period, bounds):
    sol = solve_rep_detailed(spec, period, DT)
    n, _, fixed = layout(spec, period, DT)
    x = sol.x
    assert len(x) == n and sol.x_bounds == bounds
    assert all(x[i] == v for i, v in fixed.items())
    assert x.min() >= 0.0 and x.max() <= 1.0
    assert np.abs(np.diff(x)).max() <= spec.max_step * (1 + 1e-9)
    if bounds:
        relaxed = paced.build_qp(spec, n, layout(spec, period, DT)[1], fixed, x_bounds=False)
        assert qp_x(relaxed).max() > 1.01  # the bound is needed


def test_infeasible_and_degenerate_periods():
    spec = RepSpec((1.0,), 0.0, 0.01)  # 1.0 over the free steps between samples 2 and n − 3
    assert solve_rep(spec, 1.03, DT) is None       # 99 steps of at most 0.01
    assert solve_rep(spec, 1.04, DT) is None       # exactly 100 steps at the cap: no interior
    assert solve_rep(spec, 1.05, DT) is not None
    assert solve_rep(spec, 0.03, DT) is None       # stroke shorter than 4 samples


def test_unverified_answer_raises(monkeypatch):
    real = paced._clarabel

    def sloppy(qp, extra):  # every setting's answer off by 1e-6, as an ADMM solver's would be
        z, y, status, iters = real(qp, extra)
        return z + 1e-6, y, status, iters

    monkeypatch.setattr(paced, "_clarabel", sloppy)
    with pytest.raises(SolverFailure, match="no optimum"):
        solve_rep(CIRC, 10.0, DT)
