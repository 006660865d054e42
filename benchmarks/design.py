"""Excitation-design benchmark: the paper's pattern, a ±20° grid and optimised designs at equal time.

Every pattern gets the same acquisition budget (default 60 s) on the simulated rig with the
paper's encoders (1440/1440/4096 counts per rev, servo settling within a count), stop-and-go:
ruckig jerk-limited moves at the default RIG limits + a settle time of 0.3 s per pose, including
the return to neutral. For each pattern the table gives the Cramér-Rao bound at the truth and the
Monte-Carlo RMS axis error of the paper's equal-weight estimator and of the ML estimator
(``identification.fit.identify``), and how far the pattern goes beyond the patient's ROM
(default DF 20, PF 40, INV 30, EV 15) for the truth's axes (the designs constrain the ROM for the
prior's nominal axes (7.3, 80, 42, 23), or for the first estimate in the sequential design).

Rows:

* ``paper (16, as published)`` — the paper's 16 poses once (≈ 20 s);
* ``paper ×k (60 s)`` — the paper's pattern repeated (serpentine) as often as fits the budget;
* ``grid ±20° N×N (60 s)`` — the finest ±20° grid whose tour fits the budget;
* ``design one-shot, ROM on all prior points`` — one-shot A-optimal design over the prior
  population of axes with the default safety criterion (``ankle-ocp design --one-shot``);
* ``design one-shot, ROM on nominal only`` — the same with the ROM imposed on the prior mean only
  (``--rom-on nominal``, the previous default);
* ``design: sequential`` — the default workflow of ``ankle-ocp design``: a safe population design
  for the first 15 s, identify, re-optimise the remaining time for that estimate with the first
  session's information added (``identification.sequential``); Monte-Carlo re-runs the whole
  two-stage procedure per trial (each trial has its own second stage), and its CRB column is the
  RMS over trials of the bound of the poses *actually used* in that trial.

``ML/CRB`` is the ratio of the ML Monte-Carlo RMS error to the bound, per axis. ``pop. inside``:
share of 1000 patients drawn from the prior whose joint angles stay inside the ROM at every pose
(not meaningful for the sequential row, designed for this patient).

``--continuous`` (optional, a separate fast run, ≈ 2 min with ``--trials 20``): instead of the rows
above, the one-shot design (ROM on all prior points) stop-and-go as reference, and a
continuous-acquisition row on the same budget: a jerk-limited path through the design's poses
(forward, then back in reverse order, as often as fits the budget; no settling), recorded as
100 Hz telemetry (``hil.continuous``) with the platform encoder reading 40 ms late; the lag is
estimated per trial (``estimate_lag``) and compensated, and ML identifies 300 rows spread
evenly in time (``identify_continuous``). ``hil.continuous.simulate_telemetry`` reads the
nominal path exactly (no random term for the paper's noiseless encoders: every seed would give
the same data), so the benchmark adds the servo's tracking error: at every pose arrival each
gimbal is off by U(±½ count) (the stop-and-go dead-band model), linear in between. The CRB
columns of that row treat the rows as independent samples; consecutive rows share their
quantisation (and tracking) errors, so that bound can be optimistic; ML/CRB measures by how much.

Run: ``.venv/bin/python benchmarks/design.py [--trials N] [--quick] [--continuous]``.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import argparse  # noqa: E402
import math
import time

import numpy as np

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from hil.encoders import EncoderModel
from hil.patterns import paper_pattern
from hil.simulate import simulate_session
from hil.twin import ClosedChain
from identification.design import Rom, design, fill_duration, largest_grid, population_rom_excess, schedule
from identification.fisher import crb
from identification.fit import identify
from identification.sequential import redesign
from trajectories.limits import RigLimits

TRUTH_AXES = (10.0, 79.0, 42.0, 22.0)
TRUTH = PatientModel(*TRUTH_AXES)
ENC = EncoderModel.paper()


def rom_excess(poses: np.ndarray, rom: Rom) -> float:
    """Largest excursion beyond the ROM (deg, 0 = inside) for the truth's axes."""
    chain = ClosedChain(TRUTH.ttj_axis_rig(), TRUTH.stj_axis_rig())
    q = np.array([[p.alpha_deg, p.beta_deg] for p in chain.solve_path(poses[:, 0], poses[:, 1])])
    s_df, s_inv = TRUTH.clinical_signs()
    df, inv = s_df * q[:, 0], s_inv * q[:, 1]
    return float(max(0.0, df.max() - rom.df, -df.min() - rom.pf, inv.max() - rom.inv, -inv.min() - rom.ev))


def errors(res) -> tuple[float, float]:
    m = res.model
    return (axis_angle_between_deg(m.ttj_axis(), TRUTH.ttj_axis()), axis_angle_between_deg(m.stj_axis(), TRUTH.stj_axis()))


def monte_carlo(poses: np.ndarray, trials: int, seed0: int = 100) -> dict:
    out = {"ml": [], "paper": []}
    for k in range(trials):
        s, _ = simulate_session(TRUTH, poses, ENC, seed=seed0 + k)
        for est in out:
            out[est].append(errors(identify(s, ENC, estimator=est)))
    return {k: np.sqrt(np.mean(np.square(v), axis=0)) for k, v in out.items()}


CONT_LAG_S = 0.04
CONT_ROWS = 300


def continuous_poses(poses: np.ndarray, limits: RigLimits, budget_s: float) -> np.ndarray:
    """The design's poses forward, then reversed (serpentine), as many legs as the sweep fits the budget."""
    from hil.continuous import sweep_path

    out = np.asarray(poses, float)
    legs = [out, out[::-1]]
    k = 1
    while True:
        cand = np.vstack([legs[i % 2] for i in range(k + 1)])
        if sweep_path(cand, limits)[0][-1] > budget_s:
            break
        out, k = cand, k + 1
    # then as many further poses of the next leg as still fit
    nxt = legs[k % 2]
    lo, hi = 0, len(nxt)
    while lo < hi:
        m = (lo + hi + 1) // 2
        if sweep_path(np.vstack([out, nxt[:m]]), limits)[0][-1] <= budget_s:
            lo = m
        else:
            hi = m - 1
    return np.vstack([out, nxt[:lo]])


def continuous_telemetry(poses: np.ndarray, limits: RigLimits, seed: int, lag_s: float = CONT_LAG_S):
    """Telemetry of the sweep through ``poses`` (as ``hil.continuous.simulate_telemetry``), plus a
    servo tracking error of U(±½ count) per gimbal at each pose arrival, linear in between."""
    from hil.continuous import Telemetry, sweep_path

    rng = np.random.default_rng(seed)
    t, path = sweep_path(poses, limits)
    # pose arrivals: the rows where a rest-to-rest move ends exactly on its target
    targets = np.vstack([np.asarray(poses, float), np.zeros((1, 2))])
    arrive = np.flatnonzero(np.any(np.all(np.abs(path[:, None, :] - targets[None]) < 1e-9, axis=2), axis=1))
    knots = np.unique(np.r_[0, arrive, len(t) - 1])
    h = ENC.gimbal_step_deg / 2
    off = np.column_stack([np.interp(t, t[knots], rng.uniform(-h, h, len(knots))) for _ in range(2)])
    true = path + off
    chain = ClosedChain(TRUTH.ttj_axis_rig(), TRUTH.stj_axis_rig())
    phi = np.array([p.phi_deg for p in chain.solve_path(true[:, 0], true[:, 1])])
    phi_late = np.interp(t - lag_s, t, phi)
    r = ENC.read(true[:, 0], true[:, 1], phi_late, rng)
    return Telemetry(t, r[:, 0], r[:, 1], r[:, 2]), true


def _continuous_trial(job):
    from hil.continuous import identify_continuous

    poses, seed = job
    tm, _ = continuous_telemetry(poses, RigLimits(), seed)
    out = identify_continuous(tm, ENC, max_rows=CONT_ROWS)
    return out["lag"]["lag_s"], errors(out["identification"]), out["rows"]


def continuous_mc(poses: np.ndarray, limits: RigLimits, budget_s: float, trials: int, rom: Rom, seed0: int = 100) -> dict:
    """Monte-Carlo of the continuous row; the trials run in a process pool (one per CPU)."""
    from concurrent.futures import ProcessPoolExecutor
    import os

    from hil.continuous import compensate

    P = continuous_poses(poses, limits, budget_s)
    tm, true = continuous_telemetry(P, limits, seed0)
    c = compensate(tm, CONT_LAG_S)
    idx = np.unique(np.linspace(0, len(c.t_s) - 1, min(CONT_ROWS, len(c.t_s))).round().astype(int))
    used = np.interp(c.t_s[idx], tm.t_s, true[:, 0]), np.interp(c.t_s[idx], tm.t_s, true[:, 1])
    b_used = crb(TRUTH_AXES, np.column_stack(used))
    b_all = crb(TRUTH_AXES, true)
    with ProcessPoolExecutor(max_workers=max(1, min(os.cpu_count() or 1, trials))) as ex:
        res = list(ex.map(_continuous_trial, [(P, seed0 + k) for k in range(trials)]))
    lags = np.array([r[0] for r in res])
    err = np.array([r[1] for r in res])
    return {"poses": P, "duration_s": float(tm.t_s[-1]), "rows_recorded": len(tm.t_s), "rows_used": res[0][2],
            "rate_hz": 1.0 / float(np.median(np.diff(tm.t_s))), "crb_used": b_used, "crb_all": b_all,
            "ml": np.sqrt(np.mean(err ** 2, axis=0)), "lag_mean_s": float(lags.mean()),
            "lag_rms_err_s": float(np.sqrt(np.mean((lags - CONT_LAG_S) ** 2))),
            "beyond_rom": rom_excess(np.column_stack(used), rom)}


def continuous_main(args) -> None:
    rom, lim = Rom(), RigLimits()
    T = args.duration_s
    t0 = time.perf_counter()
    d = design(rom, lim, T, rom_on="all")
    t_design = time.perf_counter() - t0
    P = d.poses_deg
    b = crb(TRUTH_AXES, P)
    mc = monte_carlo(P, args.trials)
    print("  done stop-and-go reference", flush=True)
    t0 = time.perf_counter()
    cm = continuous_mc(P, lim, T, args.trials, rom)
    t_cont = time.perf_counter() - t0
    bu, ba, ml = cm["crb_used"], cm["crb_all"], cm["ml"]
    print(f"\nTruth {TRUTH_AXES}, paper encoders, budget {T:g} s, one-shot design (ROM on all prior points, "
          f"{len(P)} poses, design {t_design:.1f} s); {args.trials} trials; continuous: {cm['rate_hz']:.0f} Hz "
          f"telemetry, platform lag {1000 * CONT_LAG_S:.0f} ms estimated per trial (mean {1000 * cm['lag_mean_s']:.1f} ms, "
          f"RMS error {1000 * cm['lag_rms_err_s']:.1f} ms), {len(cm['poses'])} pose arrivals in "
          f"{cm['duration_s']:.1f} s, {cm['rows_recorded']} rows recorded; Monte-Carlo {t_cont:.0f} s\n")
    print("| acquisition | samples used | time s | CRB TTJ ° (indep.) | CRB STJ ° (indep.) | ML TTJ | ML STJ "
          "| ML/CRB TTJ | ML/CRB STJ | beyond ROM ° (truth) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    print(f"| stop-and-go, one-shot design | {len(P)} | {schedule(P, lim)[1]:.1f} | {b.ttj_sd_deg:.3f} | {b.stj_sd_deg:.3f} "
          f"| {mc['ml'][0]:.3f} | {mc['ml'][1]:.3f} | {mc['ml'][0] / b.ttj_sd_deg:.2f} | {mc['ml'][1] / b.stj_sd_deg:.2f} "
          f"| {rom_excess(P, rom):.1f} |")
    print(f"| continuous, 100 Hz, lag estimated + compensated | {cm['rows_used']} | {cm['duration_s']:.1f} "
          f"| {bu.ttj_sd_deg:.3f} | {bu.stj_sd_deg:.3f} | {ml[0]:.3f} | {ml[1]:.3f} | {ml[0] / bu.ttj_sd_deg:.2f} "
          f"| {ml[1] / bu.stj_sd_deg:.2f} | {cm['beyond_rom']:.1f} |")
    print(f"\nBound if all {cm['rows_recorded']} recorded rows were independent: {ba.ttj_sd_deg:.3f}° / {ba.stj_sd_deg:.3f}° "
          f"(ML/that bound {ml[0] / ba.ttj_sd_deg:.1f}, {ml[1] / ba.stj_sd_deg:.1f}). Consecutive rows share their "
          "quantisation errors (correlated noise), so an independent-sample bound can be optimistic: ML/CRB > 1 "
          "says by how much (ML itself uses only the rows counted as used).")


def sequential_mc(first, rom, limits, budget, trials, seed0=100):
    out = {"ml": [], "paper": []}
    bounds, ns, times, excess = [], [], [], []
    used = float(first.arrival_s[-1]) + first.info["settle_s"]
    for k in range(trials):
        s1, _ = simulate_session(TRUTH, first.poses_deg, ENC, seed=seed0 + k)
        id1 = identify(s1, ENC)
        t0 = time.perf_counter()
        d2 = redesign(id1, first.poses_deg, budget - used, rom, limits, ENC)
        times.append(time.perf_counter() - t0)
        s2, _ = simulate_session(TRUTH, d2.poses_deg, ENC, seed=seed0 + 5000 + k)
        from identification.session import Session
        s = Session(np.r_[s1.psi_deg, s2.psi_deg], np.r_[s1.theta_deg, s2.theta_deg], np.r_[s1.phi_deg, s2.phi_deg], None)
        poses = np.vstack([first.poses_deg, d2.poses_deg])
        excess.append(rom_excess(poses, rom))
        b = crb(TRUTH_AXES, poses)
        bounds.append((b.ttj_sd_deg ** 2, b.stj_sd_deg ** 2))
        ns.append(len(poses))
        for est in out:
            out[est].append(errors(identify(s, ENC, estimator=est)))
    rms = {k: np.sqrt(np.mean(np.square(v), axis=0)) for k, v in out.items()}
    return rms, np.sqrt(np.mean(bounds, axis=0)), int(np.median(ns)), poses, float(np.median(times)), max(excess)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seq-trials", type=int, default=30)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="10 trials, 5 sequential trials")
    ap.add_argument("--continuous", action="store_true",
                    help="only the continuous-acquisition comparison (one-shot design stop-and-go vs 100 Hz sweep)")
    args = ap.parse_args()
    if args.quick:
        args.trials, args.seq_trials = 10, 5
    if args.continuous:
        continuous_main(args)
        return
    rom, lim = Rom(), RigLimits()
    T = args.duration_s
    t0 = time.perf_counter()
    d_pop = design(rom, lim, T, rom_on="all")
    t_design = time.perf_counter() - t0
    t0 = time.perf_counter()
    d_nom = design(rom, lim, T, rom_on="nominal")
    t_design_nom = time.perf_counter() - t0
    t0 = time.perf_counter()
    d_first = design(rom, lim, 15.0)
    t_first = time.perf_counter() - t0
    rows = []
    pats = [("paper (16, as published)", paper_pattern()),
            (None, fill_duration(paper_pattern(), lim, T)),
            (None, largest_grid(20.0, lim, T)),
            ("design one-shot, ROM on all prior points", d_pop.poses_deg),
            ("design one-shot, ROM on nominal only", d_nom.poses_deg)]
    for name, P in pats:
        if name is None:
            if len(P) % 16 == 0 and np.allclose(P[:16], paper_pattern()):
                name = f"paper ×{len(P) // 16} ({T:g} s)"
            else:
                name = f"grid ±20° {int(round(math.sqrt(len(P))))}×{int(round(math.sqrt(len(P))))} ({T:g} s)"
        b = crb(TRUTH_AXES, P)
        mc = monte_carlo(P, args.trials)
        pop = population_rom_excess(P, rom)["inside"]
        rows.append((name, len(P), schedule(P, lim)[1], b.ttj_sd_deg, b.stj_sd_deg, mc["paper"], mc["ml"], rom_excess(P, rom), pop))
        print(f"  done {name}", flush=True)
    rms, bnd, n_seq, P_seq, t_seq, exc = sequential_mc(d_first, rom, lim, T, args.seq_trials)
    rows.append(("design: sequential (15 s safe + re-optimised)", n_seq, T, bnd[0], bnd[1], rms["paper"], rms["ml"], exc,
                 math.nan))

    print(f"\nTruth {TRUTH_AXES}, paper encoders, budget {T:g} s (settle 0.3 s/pose), ROM DF,PF,INV,EV = "
          f"{rom.df:g},{rom.pf:g},{rom.inv:g},{rom.ev:g}; {args.trials} trials ({args.seq_trials} for sequential); "
          f"design time: one-shot (ROM all) {t_design:.1f} s, one-shot (ROM nominal) {t_design_nom:.1f} s, "
          f"first stage {t_first:.1f} s, second stage {t_seq:.1f} s (median)\n")
    print("| pattern | n | time s | CRB TTJ ° | CRB STJ ° | paper-est TTJ | paper-est STJ | ML TTJ | ML STJ "
          "| ML/CRB TTJ | ML/CRB STJ | beyond ROM ° (truth) | pop. inside |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    ref = rows[0]
    for name, n, t, bt, bs, pe, ml, ok, pop in rows:
        popt = "–" if not math.isfinite(pop) else f"{100 * pop:.0f} %"
        print(f"| {name} | {n} | {t:.1f} | {bt:.3f} | {bs:.3f} | {pe[0]:.3f} | {pe[1]:.3f} | {ml[0]:.3f} | {ml[1]:.3f} "
              f"| {ml[0] / bt:.2f} | {ml[1] / bs:.2f} | {ok:.1f} | {popt} |")
    print("\nImprovement of the ML RMS error over the published paper pattern (TTJ, STJ):")
    for name, n, t, bt, bs, pe, ml, ok, pop in rows[1:]:
        print(f"  {name}: {ref[6][0] / ml[0]:.1f}x, {ref[6][1] / ml[1]:.1f}x  (bound: {ref[3] / bt:.1f}x, {ref[4] / bs:.1f}x)")


if __name__ == "__main__":
    main()
