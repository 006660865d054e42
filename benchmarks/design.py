"""Excitation-design benchmark: the paper's pattern, a ±20° grid and optimised designs at equal time.

Every pattern gets the same acquisition budget (default 60 s) of stop-and-go acquisition with the
paper's encoders (1440/1440/4096 counts per rev): ruckig jerk-limited moves at the default RIG
limits, ``hil.acquire``'s outward approach (a pre-pose six counts nearer neutral before every pose)
and a settle time of 0.3 s per pose, including the return to neutral.

Default: **on the simulated rig.** Each run acquires the pattern with ``hil.acquire.acquire`` on
``hil.sim_rig.SimRig(realtime=False, seed=k)`` (``benchmarks.rig_acquisition.sim_acquire``: the
seed draws each worm gear's friction; the pattern is shifted by up to ± half a count; the hidden
axes are the truth (10, 79, 42, 22) + U(±1°) per angle, which makes the platform's quantisation
errors differ between runs) and identifies the session with the paper's estimator and with ML
(``identify``, measurement model from the session's ``# servo_rest: edge-outward``: rest offset
per gimbal estimated with the axes). The bound is the Cramér-Rao bound at each run's hidden axes
for the poses that run actually acquired, with the twin's measurement model: edge-outward rest,
rest offsets δ marginalised (prior as identify's), the spread of each gimbal measured from the
row's true reading errors, platform step/√12; the table gives its RMS over the runs. Rows:

* ``paper (16, as published)`` — the paper's 16 poses once;
* ``paper ×k (60 s)`` — the paper's pattern repeated (serpentine) as often as fits the budget;
* ``grid ±20° N×N (60 s)`` — the finest ±20° grid whose tour fits the budget;
* ``design one-shot, ROM on all prior points`` — ``ankle-ocp design --one-shot`` (its defaults:
  edge-outward rest model, conservative spread 0.144 count, population prior, ROM on all prior
  points);
* ``design one-shot, ROM on nominal only`` — the same with ``--rom-on nominal``;
* ``design: sequential`` — the default two-stage workflow per run: acquire the safe 15 s first
  pattern, identify (ML), ``ankle-ocp design --model --session`` for the rest of the budget
  (second tour from neutral), acquire it on the same rig (not re-zeroed), identify both sessions
  together;
* ``design: sequential, continuous second stage`` (``--cont-runs``, default 30) — the same first
  stage and redesign, but the second stage's poses swept continuously for the rest of the budget
  (``acquire --continuous``, every 100 Hz row, the platform encoder reading 40 ms late) and
  identified on their own (``benchmarks.continuous_rig.sequential_continuous``). It has no bound
  column: consecutive rows share their errors, and no Cramér-Rao bound of that likelihood is
  computed here; its reported (sandwich) sd is compared instead, and how far the *path* (not only
  the poses) goes beyond the ROM.

A second table sets ML against the bound *for this rig* (:func:`benchmarks.research.crb_at_rest_offsets`):
the Monte-Carlo keeps the twin's coast, so δ is fixed at each run's true offsets and identify's prior on
it is a bias (its pull towards the prior mean), not a random draw as in the main table's bound. A third
gives the reported sd (RMS/sd, share inside the 95 % cones), χ²/dof, the spread
identify estimated and the twin's true one; a fourth the bound under other measurement models
(δ known, δ without prior, uniform quantisation); a fifth (:func:`repeatable_rest`) ML's RMS
predicted to first order from the twin's actual errors, the part of them that repeats at each pose
from run to run and the δ prior's offset from the twin's coast included (fixed patterns without
revisits). ML/bound carries its sampling error (±, from the spread of the squared errors); a sixth
(:func:`linear_check`) holds each run's ML error against its first-order prediction L·e from the run's
own reading errors, and a seventh gives ML/bound with a control variate: the linearised estimator's
error computed under the bound's error model, plus the sampled ML − L·e difference (± a fraction of a
per cent instead of the plain ratio's ±5–7 %; stop-and-go rows, the sequential one with a δ pair per
session).
``--save``/``--load`` keep the per-run results (each sample's true reading errors included).

``--offline``: the earlier table, which isolates the estimator: offline sessions
(``ankle_ocp.simulate``) with uniform quantisation (σ = step/√12) and designs for that model.

``--rom-tradeoff``: bounds only, for designs whose ROM is widened by ``--widen`` degrees, against
how far they go beyond the normal ROM (truth, population): what a given STJ improvement costs.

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

The designed rows above are unguarded designs (``safety=None``, and the second stages
``safe=False``: the designs these rows were measured with, before the population rule was the
default of ``ankle-ocp design``); ``benchmarks/design_safety.py`` measures the rule and its price.

``--product``: the product itself at the same seeds and hidden axes: ``ankle-ocp design --one-shot``
with its defaults (the population rule) acquired as the rows above, and the whole ``ankle-ocp
session`` pipeline (population-safe first stage, both acquisitions inside their envelopes, the
second stage designed with its rule, the joint fit) on ``SimRig(seed=k)`` through
:mod:`ankle_ocp.app.pipeline` (no pattern shift: the session acquires the designed poses).

Run: ``.venv/bin/python benchmarks/design.py [--runs N] [--quick] [--offline [--trials N]]
[--rom-tradeoff] [--continuous] [--product]``.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import argparse  # noqa: E402
import math
import time
from dataclasses import dataclass

import numpy as np

from ankle_ocp.model import PatientModel
from benchmarks.rig_acquisition import axis_errors, rest_spread, shifted, sim_acquire
from ankle_ocp.encoders import EDGE_COAST_PRIOR_SD_COUNTS, EDGE_COAST_SD_COUNTS, EDGE_SPREAD_START_COUNTS, EncoderModel
from ankle_ocp.formats.pattern import paper_pattern
from ankle_ocp.simulate import simulate_session
from ankle_ocp.chain import ChainModel, solve_path
from ankle_ocp.rom import Rom
from identification.design import design
from identification.path_safety import population_rom_excess, rom_excess_deg
from identification.tour import schedule
from identification.fisher import REST_PRIOR, axis_variances, crb
from benchmarks.research import (axis_errors_deg, crb_at_rest_offsets, crb_sessions, fill_duration, largest_grid,
                                 reading_influence, rest_prior_pull)
from identification.fit import identify
from identification.sequential import redesign
from ankle_ocp.formats.session import Session, combine_sessions
from ankle_ocp.limits import RigLimits

TRUTH_AXES = (10.0, 79.0, 42.0, 22.0)
TRUTH = PatientModel(*TRUTH_AXES)
ENC = EncoderModel.paper()


def rom_excess(poses: np.ndarray, rom: Rom) -> float:
    """Largest excursion beyond the ROM (deg, 0 = inside) for the truth's axes."""
    chain = ChainModel.from_patient(TRUTH, with_positions=False)
    q = np.array([[p.alpha_deg, p.beta_deg] for p in solve_path(chain, poses[:, 0], poses[:, 1])])
    s_df, s_inv = TRUTH.clinical_signs()
    df, inv = s_df * q[:, 0], s_inv * q[:, 1]
    return float(max(0.0, df.max() - rom.df, -df.min() - rom.pf, inv.max() - rom.inv, -inv.min() - rom.ev))


def errors(res, truth: PatientModel = TRUTH) -> tuple[float, float]:
    e = axis_errors(res.model, truth)
    return e["ttj"], e["stj"]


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
    """The design's poses forward, back, forward ... as far as the sweep fits the budget: the same
    sweep ``ankle-ocp acquire --continuous --duration-s`` drives (:func:`hil.continuous.fill_sweep`)."""
    from hil.continuous import fill_sweep

    return fill_sweep(poses, limits, budget_s)


def continuous_telemetry(poses: np.ndarray, limits: RigLimits, seed: int, lag_s: float = CONT_LAG_S):
    """Telemetry of the sweep through ``poses`` (as ``hil.continuous.simulate_telemetry``), plus a
    servo tracking error of U(±½ count) per gimbal at each pose arrival, linear in between."""
    from hil.continuous import sweep_path
    from identification.continuous import Telemetry

    rng = np.random.default_rng(seed)
    t, path = sweep_path(poses, limits)
    # pose arrivals: the rows where a rest-to-rest move ends exactly on its target
    targets = np.vstack([np.asarray(poses, float), np.zeros((1, 2))])
    arrive = np.flatnonzero(np.any(np.all(np.abs(path[:, None, :] - targets[None]) < 1e-9, axis=2), axis=1))
    knots = np.unique(np.r_[0, arrive, len(t) - 1])
    h = ENC.gimbal_step_deg / 2
    off = np.column_stack([np.interp(t, t[knots], rng.uniform(-h, h, len(knots))) for _ in range(2)])
    true = path + off
    chain = ChainModel.from_patient(TRUTH, with_positions=False)
    phi = np.array([p.phi_deg for p in solve_path(chain, true[:, 0], true[:, 1])])
    phi_late = np.interp(t - lag_s, t, phi)
    r = ENC.read(true[:, 0], true[:, 1], phi_late, rng)
    return Telemetry(t, r[:, 0], r[:, 1], r[:, 2]), true


def _continuous_trial(job):
    from identification.continuous import identify_continuous

    poses, seed = job
    tm, _ = continuous_telemetry(poses, RigLimits(), seed)
    out = identify_continuous(tm, ENC, max_rows=CONT_ROWS)
    return out["lag"]["lag_s"], errors(out["identification"]), out["rows"]


def continuous_mc(poses: np.ndarray, limits: RigLimits, budget_s: float, trials: int, rom: Rom, seed0: int = 100) -> dict:
    """Monte-Carlo of the continuous row; the trials run on the study engine (a worker per CPU)."""
    import os

    from identification.continuous import compensate

    P = continuous_poses(poses, limits, budget_s)
    tm, true = continuous_telemetry(P, limits, seed0)
    c = compensate(tm, CONT_LAG_S)
    idx = np.unique(np.linspace(0, len(c.t_s) - 1, min(CONT_ROWS, len(c.t_s))).round().astype(int))
    used = np.interp(c.t_s[idx], tm.t_s, true[:, 0]), np.interp(c.t_s[idx], tm.t_s, true[:, 1])
    b_used = crb(TRUTH_AXES, np.column_stack(used))
    b_all = crb(TRUTH_AXES, true)
    res = _map(_continuous_trial, [((P, seed0 + k),) for k in range(trials)],
               max(1, min(os.cpu_count() or 1, trials)))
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
    used = float(first.arrival_s[-1]) + first.info.settle_s
    for k in range(trials):
        s1, _ = simulate_session(TRUTH, first.poses_deg, ENC, seed=seed0 + k)
        id1 = identify(s1, ENC)
        t0 = time.perf_counter()
        d2 = redesign(id1, first.poses_deg, budget - used, rom, limits, ENC, safe=False)
        times.append(time.perf_counter() - t0)
        s2, _ = simulate_session(TRUTH, d2.poses_deg, ENC, seed=seed0 + 5000 + k)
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


def offline_main(args) -> None:
    """The offline table: simulated sessions with uniform quantisation (isolates the estimator)."""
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




# --- on the simulated rig (default) -------------------------------------------------------------

#: the bound at the truth uses the twin's own rest model: edge-outward, with the spread of each
#: gimbal measured from the true reading errors of the row's runs themselves (:func:`rig_spread`)
RIG_SHIFT_COUNTS = 0.5
#: each run's hidden axes: TRUTH_AXES + U(±RIG_JITTER_DEG) per angle. Without it the platform's
#: quantisation errors hardly change between runs (acquire snaps the poses to whole counts and the
#: gimbals rest within a few hundredths of a count, so φ falls at the same place in its count):
#: measured on the one-shot design over 8 runs, the per-pose mean platform error was 0.19 count
#: RMS at 0° jitter, 0.11–0.12 at 0.5–1° (0.289/√8 = 0.10 if independent)
RIG_JITTER_DEG = 1.0


@dataclass(frozen=True)
class TwinEncoders(EncoderModel):
    """The paper's encoders, edge-outward rest, with a spread per gimbal (counts) instead of one."""

    spread_counts: tuple[float, float] = (EDGE_COAST_SD_COUNTS, EDGE_COAST_SD_COUNTS)

    def sigma_deg(self) -> np.ndarray:
        s = np.array(super().sigma_deg(), float)
        s[:2] = self.gimbal_step_deg * np.asarray(self.spread_counts, float)
        return s


def design_encoders() -> EncoderModel:
    """What ``ankle-ocp design`` assumes by default: edge-outward, conservative spread."""
    return EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=EDGE_SPREAD_START_COUNTS)


def _identify_all(session, truth: PatientModel) -> dict:
    """Both estimators on one rig session (measurement model from its ``# servo_rest:`` line)."""
    out = {}
    for est in ("ml", "paper"):
        try:
            r = identify(session, estimator=est)
        except Exception as exc:  # noqa: BLE001  (a failed fit is counted, not fatal)
            out[est] = {"failed": f"{type(exc).__name__}: {exc}"}
            continue
        fit = r.model.extra["fit"]
        out[est] = {"err": list(errors(r, truth)), "sd": [r.sd_deg["ttj"], r.sd_deg["stj"]],
                    "ci": [r.ci95_deg["ttj"], r.ci95_deg["stj"]], "chi2dof": fit["chi2"] / fit["dof"],
                    "spread": fit["weights"]["rest"].get("spread_sd_counts")}
    return out


def _acquired(a: dict) -> dict:
    s = a["session"]
    delta, spread = rest_spread(a["rest"], s)
    return {"poses": np.column_stack([s.psi_deg, s.theta_deg]).tolist(), "t_s": a["t_s"],
            "rest": a["rest"][:, :2].tolist(), "rest_phi": a["rest"][:, 2].tolist(), "signs": _signs(s).tolist(),
            "true_delta": delta.tolist(), "true_spread": spread.tolist()}


def _signs(session) -> np.ndarray:
    return EncoderModel.paper(rest="edge-outward").rest_signs(
        np.column_stack([session.psi_deg, session.theta_deg, session.phi_deg]))


def _run_truth(seed: int) -> tuple[np.random.Generator, tuple]:
    rng = np.random.default_rng(20_000 + seed)
    return rng, tuple(float(v) for v in np.array(TRUTH_AXES) + rng.uniform(-RIG_JITTER_DEG, RIG_JITTER_DEG, 4))


def rig_run(poses: np.ndarray, seed: int) -> dict:
    """One acquisition of ``poses`` (shifted by up to ± half a count) on ``SimRig(seed=seed)`` with
    hidden axes near the truth (:data:`RIG_JITTER_DEG`), identified with both estimators."""
    rng, axes = _run_truth(seed)
    a = sim_acquire(shifted(poses, rng, RIG_SHIFT_COUNTS), seed, axes)
    if a["unreachable"]:
        return {"unreachable": a["unreachable"]}
    return {"axes": axes, **_acquired(a), **_identify_all(a["session"], PatientModel(*axes))}


def rig_sequential_run(first, rom: Rom, limits: RigLimits, budget_s: float, seed: int) -> dict:
    """The default two-stage workflow on one rig: acquire the safe first pattern, identify (ML),
    ``design --model --session`` for the rest of the budget (start at neutral, as the CLI), acquire
    that on the same rig (not re-zeroed), identify both sessions together."""
    from identification.sequential import prior_from_identification, redesign_for_prior

    rng, axes = _run_truth(seed)
    truth = PatientModel(*axes)
    a1 = sim_acquire(shifted(first.poses_deg, rng, RIG_SHIFT_COUNTS), seed, axes)
    if a1["unreachable"]:
        return {"unreachable": a1["unreachable"]}
    s1 = a1["session"]
    id1 = identify(s1)
    t0 = time.perf_counter()
    done = np.column_stack([s1.psi_deg, s1.theta_deg])
    d2 = redesign_for_prior(prior_from_identification(id1), done, budget_s - first.total_s, rom, limits,
                            design_encoders(), start_deg=(0.0, 0.0), safe=False)
    t_design = time.perf_counter() - t0
    a2 = sim_acquire(shifted(d2.poses_deg, rng, RIG_SHIFT_COUNTS), seed, None, {"zero": False}, rig=a1["rig"])
    if a2["unreachable"]:
        return {"unreachable": a2["unreachable"]}
    s2 = a2["session"]
    s = combine_sessions([s1, s2], ["first stage", "second stage"])   # a rest-offset pair per stage
    both = {"session": s, "rest": np.vstack([a1["rest"], a2["rest"]]), "t_s": a1["t_s"] + a2["t_s"]}
    return {"axes": axes, **_acquired(both), **_identify_all(s, truth), "design_s": t_design, "n_first": s1.n,
            "first_err": list(errors(id1, truth)),
            "true_delta_sessions": [rest_spread(a1["rest"], s1)[0].tolist(), rest_spread(a2["rest"], s2)[0].tolist()]}


def rig_spread(runs: list[dict]) -> np.ndarray:
    """Pooled spread (counts) of the rest position around each run's own offset, per gimbal."""
    ok = [r for r in runs if "unreachable" not in r]
    return np.sqrt(np.mean([np.square(r["true_spread"]) for r in ok], axis=0))


def rig_summary(runs: list[dict]) -> dict:
    """Bound (RMS over runs of the bound of the poses each run acquired, at its hidden axes, with the
    twin's rest model and the row's measured spread), Monte-Carlo RMS, mean reported sd, share
    inside the 95 % cones, per estimator and axis."""
    ok = [r for r in runs if "unreachable" not in r]
    enc = TwinEncoders(rest="edge-outward", spread_counts=tuple(float(x) for x in rig_spread(ok)))
    out = {"runs": len(ok), "skipped": len(runs) - len(ok), "n": int(np.median([len(r["poses"]) for r in ok])),
           "t_s": float(np.mean([r["t_s"] for r in ok])), "true_spread": rig_spread(ok).tolist(),
           "true_delta": np.mean([r["true_delta"] for r in ok], axis=0).tolist()}
    # the bound as identify's model has it (δ prior), and for comparison: δ known, δ without prior,
    # and the uniform-quantisation model of the offline table
    variants = {"bound": (enc, REST_PRIOR), "bound_known": (enc, 0), "bound_noprior": (enc, None),
                "bound_uniform": (ENC, REST_PRIOR)}
    for key, (e, pr) in variants.items():
        b2 = []
        for r in ok:
            P = np.asarray(r["poses"])
            if "n_first" in r and pr != 0:    # two sessions identified together: a δ pair each
                b = crb_sessions(r["axes"], [P[:r["n_first"]], P[r["n_first"]:]], e, rest_prior_sd_counts=pr)
            else:
                b = crb(r["axes"], P, e, rest_prior_sd_counts=pr)
            b2.append((b.ttj_sd_deg ** 2, b.stj_sd_deg ** 2))
        out[key] = np.sqrt(np.mean(b2, axis=0))
    # the bound for this rig: δ fixed at each run's true offsets (the twin's coast), identify's prior
    # pulling towards its mean (crb_at_rest_offsets: the Monte-Carlo keeps the rig, so the prior's sd
    # is not a random draw here but a bias, and its variance is traded for it)
    b2 = []
    for r in ok:
        P = np.asarray(r["poses"])
        if "n_first" in r:
            pats, true = [P[:r["n_first"]], P[r["n_first"]:]], r.get("true_delta_sessions", [r["true_delta"]] * 2)
        else:
            pats, true = P, r["true_delta"]
        b = crb_at_rest_offsets(r["axes"], pats, enc, true)
        b2.append((b.ttj_sd_deg ** 2, b.stj_sd_deg ** 2))
    out["bound_rig"] = np.sqrt(np.mean(b2, axis=0))
    for est in ("ml", "paper"):
        good = [r[est] for r in ok if "failed" not in r[est]]
        err, sd, ci = (np.array([g[f] for g in good]) for f in ("err", "sd", "ci"))
        # sampling error of the RMS (relative): half that of the mean square
        rel = 0.5 * np.std(err ** 2, axis=0, ddof=1) / np.sqrt(len(err)) / np.mean(err ** 2, axis=0)
        out[est] = {"failed": len(ok) - len(good), "rms": np.sqrt(np.mean(err ** 2, axis=0)), "rms_rel_se": rel,
                    "sd": sd.mean(axis=0), "inside": np.mean(err <= ci, axis=0),
                    "chi2dof": float(np.mean([g["chi2dof"] for g in good])),
                    "spread": float(np.mean([g["spread"] for g in good if g["spread"] is not None] or [math.nan]))}
    return out


def repeatable_rest(runs: list[dict]) -> dict | None:
    """ML's error predicted to first order from what the twin's errors really are, for a fixed pattern.

    The bound treats every rest error as random and δ's prior as a random draw. On the twin neither
    holds exactly: (1) a share of the rest error repeats from run to run at the same pose (the coast
    depends on the move into the pose, the same on every run of a pattern): each pose's mean over the
    runs of s·(reading − true) − δ; (2) δ itself is the twin's, the same in every run, while the prior
    is centred elsewhere (coast 0.25 count). Both are biases, the same in every run, so a
    row's RMS is ≈ √(random² + bias²) and can sit above or below the bound by more than the sampling
    error. Linearised ML (:func:`reading_influence`, :func:`rest_prior_pull`, identify's measurement
    model of each run): random part from the within-pose spread and the platform's step/√12, bias
    from (1) and (2). ``None`` for patterns that differ between runs (the sequential second stage) and for patterns that
    revisit a pose (paper ×2: the revisit re-reads correlated errors within the run, not modelled here)."""
    ok = [r for r in runs if "unreachable" not in r and "failed" not in r["ml"]]
    if len({len(r["poses"]) for r in ok}) != 1 or "n_first" in ok[0]:
        return None
    P0 = np.round(np.asarray(ok[0]["poses"]), 6)
    if len(np.unique(P0, axis=0)) < len(P0):      # revisits: their errors within a run are correlated too
        return None
    E = np.array([np.asarray(r["signs"]) * np.asarray(r["rest"]) - np.asarray(r["true_delta"]) for r in ok])
    rep_c, within = E.mean(axis=0), E.std(axis=0, ddof=1)      # (n, 2) counts
    # the platform's error (platform counts), if the runs recorded it; else uniform quantisation assumed
    has_phi = all("rest_phi" in r for r in ok)
    if has_phi:
        Ep = np.array([r["rest_phi"] for r in ok])
        rep_p, within_p = Ep.mean(axis=0), Ep.std(axis=0, ddof=1)
    else:
        rep_p, within_p = np.zeros(E.shape[1]), np.full(E.shape[1], 1.0 / math.sqrt(12.0))
    base = EncoderModel.paper()
    step, pstep = base.gimbal_step_deg, base.platform_step_deg
    prior_delta = 0.5 - np.asarray(base.coast_prior_counts)
    parts = {"rest": [], "prior": [], "random": [], "predicted": []}
    for r in ok:
        enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=r["ml"]["spread"])
        P, sg = np.asarray(r["poses"]), np.asarray(r["signs"])
        L = reading_influence(r["axes"], P, enc)                       # (4, n, 3)
        e = np.zeros((len(P), 3))
        e[:, :2] = sg * rep_c * step
        e[:, 2] = rep_p * pstep
        b_rest = L.reshape(4, -1) @ np.radians(e).ravel()
        b_prior = rest_prior_pull(r["axes"], P, enc) @ np.radians((prior_delta - np.asarray(r["true_delta"])) * step)
        sd = np.column_stack([within * step, within_p * pstep])   # (n, 3) deg
        Ls = L * np.radians(sd)[None]
        C = np.einsum("anr,bnr->ab", Ls, Ls)
        b = b_rest + b_prior
        parts["rest"].append(np.square(axis_errors_deg(b_rest, r["axes"])))
        parts["prior"].append(np.square(axis_errors_deg(b_prior, r["axes"])))
        parts["random"].append(np.degrees(np.sqrt(axis_variances(C, np.radians(r["axes"])))) ** 2)
        parts["predicted"].append(np.degrees(np.sqrt(axis_variances(C + np.outer(b, b), np.radians(r["axes"])))) ** 2)
    out = {k: np.sqrt(np.mean(v, axis=0)) for k, v in parts.items()}
    return {**out, "repeat_counts": np.sqrt(np.mean(rep_c ** 2, axis=0)),
            "within_counts": np.sqrt(np.mean(within ** 2, axis=0)), "has_phi": has_phi,
            "repeat_phi": float(np.sqrt(np.mean(rep_p ** 2))), "within_phi": float(np.sqrt(np.mean(within_p ** 2)))}


def print_repeatable_rest(results: dict) -> None:
    rows = {name: repeatable_rest(v["runs"]) for name, v in results.items()}
    print("\nML's error predicted to first order from the twin's actual errors (fixed patterns): the rest error that "
          "repeats at each pose from run to run (RMS over the poses, counts) and its spread within a pose, the axis "
          "bias of that repeatable part and of δ's prior mean against the twin's δ, the random part (within-pose "
          "spread of each reading), and the prediction √(random² + bias²) against ML. Counts of each encoder; runs "
          "saved before the platform's error was recorded assume it repeats nothing (σ = 1/√12 count):\n")
    print("| pattern | repeatable ψ, θ, φ | within ψ, θ, φ | bias: repeatable errors TTJ / STJ ° "
          "| bias: δ prior mean TTJ / STJ ° "
          "| random TTJ / STJ ° | predicted TTJ / STJ ° | ML RMS TTJ / STJ ° | ML / predicted TTJ, STJ |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, d in rows.items():
        if d is None:
            continue
        s = rig_summary(results[name]["runs"])["ml"]
        ml, se = s["rms"], s["rms_rel_se"]
        phi = (f"{d['repeat_phi']:.3f}", f"{d['within_phi']:.3f}") if d["has_phi"] else ("–", "(√1/12)")
        print(f"| {name} | {d['repeat_counts'][0]:.3f}, {d['repeat_counts'][1]:.3f}, {phi[0]} "
              f"| {d['within_counts'][0]:.3f}, {d['within_counts'][1]:.3f}, {phi[1]} "
              f"| {d['rest'][0]:.3f} / {d['rest'][1]:.3f} "
              f"| {d['prior'][0]:.3f} / {d['prior'][1]:.3f} | {d['random'][0]:.3f} / {d['random'][1]:.3f} "
              f"| {d['predicted'][0]:.3f} / {d['predicted'][1]:.3f} | {ml[0]:.3f} / {ml[1]:.3f} "
              f"| {ml[0] / d['predicted'][0]:.2f} ± {se[0] * ml[0] / d['predicted'][0]:.2f}, "
              f"{ml[1] / d['predicted'][1]:.2f} ± {se[1] * ml[1] / d['predicted'][1]:.2f} |")


def linear_check(runs: list[dict]) -> dict | None:
    """Each run's ML error against its first-order prediction L·e from *that run's* reading errors.

    Why: if ML's axis error equals L·e (L = :func:`reading_influence` at the run's hidden axes, e the
    twin's true reading errors of the run, the gimbals' corrected by the prior mean offset as identify
    starts), the estimator is as efficient as the linearised ML, and any gap to the bound lies in the
    errors themselves: in their variance (the bound takes the platform's as step²/12) or in
    correlations between the poses (the bound takes them independent). The φ part is split that
    way: the diagonal Σᵢ Lᵢ²eᵢ² (its mean against Σᵢ Lᵢ²/12) and the cross-pose rest Σ_{i≠j} LᵢLⱼeᵢeⱼ
    (mean 0 if independent; ± its standard error over the runs). Two sessions identified together (the
    sequential row): a δ pair each, in L, in the bias and in the bound.

    The same pairing gives ML's ratio to the bound *without* the Monte-Carlo's sampling error (a
    control variate): ML's mean squared error is E[L·e²] + E[ML² − L·e²]; the first term is computed
    exactly under the bound's own error model (each run's true spread and δ, platform step²/12,
    independent between poses, a revisit re-reading its pose's errors: ``lin_model``), the second is
    sampled, and ML² − L·e² varies little from run to run.
    So ``cv`` answers "does ML attain the bound for errors as the bound assumes them" to ± a fraction of
    a per cent, and the φ columns say how far the twin's errors were from that assumption in this set."""
    ok = [r for r in runs if "unreachable" not in r and "failed" not in r.get("ml", {"failed": 1})
          and "rest_phi" in r]
    if not ok:
        return None
    base = EncoderModel.paper()
    step, pstep = math.radians(base.gimbal_step_deg), math.radians(base.platform_step_deg)
    prior_delta = 0.5 - np.asarray(base.coast_prior_counts)
    acc = {k: [] for k in ("ml", "lin", "mismatch", "gimbals", "gimbals_model", "phi_diag", "phi_cross",
                           "phi_model", "bound", "lin_model")}
    for r in ok:
        ax = np.radians(r["axes"])
        rest, sg = np.asarray(r["rest"]), np.asarray(r["signs"])
        e_phi = np.asarray(r["rest_phi"]) * pstep
        e_g = (rest - sg * prior_delta) * step
        enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=r["ml"]["spread"])
        P = np.asarray(r["poses"], float)
        n1 = r.get("n_first", len(P))
        ses = (np.arange(len(P)) >= n1).astype(int)                      # the session of each sample
        true_delta = np.asarray(r.get("true_delta_sessions", [r["true_delta"]] * 2), float)
        L = reading_influence(r["axes"], P - rest * base.gimbal_step_deg, enc, sessions=ses)

        def var(d):     # (TTJ, STJ) squared tangent error of an axis-angle error vector d (rad²)
            return np.array(axis_variances(np.outer(d, d), ax))

        d_g = np.einsum("anc,nc->a", L[:, :, :2], e_g)
        d_phi = L[:, :, 2] @ e_phi
        ml = np.radians(np.asarray(r["ml"]["err"], float)) ** 2
        acc["ml"].append(ml)
        acc["lin"].append(var(d_g + d_phi))
        acc["mismatch"].append(np.abs(np.sqrt(ml) - np.sqrt(var(d_g + d_phi))))
        acc["gimbals"].append(var(d_g))
        sp = np.asarray(r["true_spread"]) * step
        b = np.einsum("anc,nc->a", L[:, :, :2], sg * (true_delta[ses] - prior_delta) * step)
        Cg = np.einsum("anc,c,bnc->ab", L[:, :, :2], sp ** 2, L[:, :, :2])
        acc["gimbals_model"].append(np.array(axis_variances(Cg + np.outer(b, b), ax)))
        per = np.array([axis_variances(np.outer(L[:, i, 2], L[:, i, 2]), ax) for i in range(L.shape[1])])  # (n, 2)
        diag = (per * (e_phi ** 2)[:, None]).sum(axis=0)
        acc["phi_diag"].append(diag)
        acc["phi_cross"].append(var(d_phi) - diag)
        acc["phi_model"].append(per.sum(axis=0) * pstep ** 2 / 12)
        # the bound's error model: a revisited pose re-reads its errors (fisher.joint_information
        # counts it once), so the samples of one pose share them
        _, grp = np.unique(np.column_stack([np.round(P, 6), ses]), axis=0, return_inverse=True)
        Lg = np.zeros((L.shape[0], int(grp.max()) + 1, 3))
        np.add.at(Lg, (slice(None), grp.ravel()), L)
        Cg = np.einsum("anc,c,bnc->ab", Lg[:, :, :2], sp ** 2, Lg[:, :, :2])
        Cphi = Lg[:, :, 2] @ Lg[:, :, 2].T * pstep ** 2 / 12
        acc["lin_model"].append(np.array(axis_variances(Cg + np.outer(b, b) + Cphi, ax)))
        twin = TwinEncoders(rest="edge-outward", spread_counts=tuple(float(x) for x in r["true_spread"]))
        bnd = crb_at_rest_offsets(r["axes"], [P[:n1], P[n1:]] if n1 < len(P) else P, twin,
                                  true_delta if n1 < len(P) else r["true_delta"])
        acc["bound"].append(np.radians([bnd.ttj_sd_deg, bnd.stj_sd_deg]) ** 2)
    a = {k: np.array(v) for k, v in acc.items()}
    n = len(ok)
    rms = {k: np.degrees(np.sqrt(a[k].mean(axis=0))) for k in ("ml", "lin", "gimbals", "gimbals_model", "phi_model")}
    phi_all = np.concatenate([np.asarray(r["rest_phi"]) for r in ok])
    bound = a["bound"].mean(axis=0)

    def rms_ratio(mse: np.ndarray, sampled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """√(mse / bound) and its standard error from the run-to-run spread of the sampled term."""
        ratio = np.sqrt(mse / bound)
        return ratio, 0.5 * sampled.std(axis=0, ddof=1) / math.sqrt(n) / mse * ratio

    excess = a["ml"] - a["lin"]                      # sampled; E[(L·e)²] is lin_model, computed
    cv, cv_se = rms_ratio(excess.mean(axis=0) + a["lin_model"].mean(axis=0), excess)
    mc, mc_se = rms_ratio(a["ml"].mean(axis=0), a["ml"])
    return {**rms, "runs": n, "cv": cv, "cv_se": cv_se, "mc": mc, "mc_se": mc_se,
            "lin_model": np.sqrt(a["lin_model"].mean(axis=0) / bound),
            "max_mismatch": np.degrees(a["mismatch"].max(axis=0)),
            "phi_diag": a["phi_diag"].mean(axis=0) / a["phi_model"].mean(axis=0),
            "phi_cross": a["phi_cross"].mean(axis=0) / a["phi_model"].mean(axis=0),
            "phi_cross_se": a["phi_cross"].std(axis=0, ddof=1) / math.sqrt(n) / a["phi_model"].mean(axis=0),
            "phi_sd_counts": float(phi_all.std())}


def print_linear_check(results: dict) -> None:
    checks = {name: d for name, v in results.items() if (d := linear_check(v["runs"])) is not None}
    print("\nML against its first-order prediction L·e from each run's own reading errors (L: reading_influence at "
          "the run's hidden axes): if they agree, ML is as good as the linearised estimator and what is left of the "
          "gap to the bound lies in the twin's errors. Gimbals: their part of L·e against the spread and δ-prior "
          "bias the bound for this rig has; platform φ: its variance part and its cross-pose part, each relative "
          "to the bound's step²/12 independent (cross-pose 0 if the poses' errors are independent):\n")
    print("| pattern | runs | ML RMS TTJ / STJ ° | L·e RMS | max per-run abs(ML − L·e) ° | gimbals' part / bound's ° "
          "| φ variance part / bound's TTJ, STJ | φ cross-pose part / bound's TTJ, STJ | φ error sd (counts; "
          "uniform 0.289) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, d in checks.items():
        print(f"| {name} | {d['runs']} | {d['ml'][0]:.3f} / {d['ml'][1]:.3f} | {d['lin'][0]:.3f} / {d['lin'][1]:.3f} "
              f"| {d['max_mismatch'][0]:.4f} / {d['max_mismatch'][1]:.4f} "
              f"| {d['gimbals'][0]:.3f} / {d['gimbals_model'][0]:.3f}, {d['gimbals'][1]:.3f} / {d['gimbals_model'][1]:.3f} "
              f"| {d['phi_diag'][0]:.3f}, {d['phi_diag'][1]:.3f} "
              f"| {d['phi_cross'][0]:+.3f} ± {d['phi_cross_se'][0]:.3f}, {d['phi_cross'][1]:+.3f} ± "
              f"{d['phi_cross_se'][1]:.3f} | {d['phi_sd_counts']:.3f} |")
    print("\nML against the bound for this rig without the Monte-Carlo's sampling error (control variate, "
          "`linear_check`): ML's mean squared error = E[(L·e)²] under the bound's own error model (computed, not "
          "sampled) + the sampled mean of ML² − (L·e)², which hardly varies between runs. It answers whether ML "
          "attains the bound for errors as the bound models them; the plain Monte-Carlo ratio of the same runs "
          "(per-run bound, each run's true spread) also carries how the twin's errors fell in this run set (the φ "
          "columns above). Linearised: the linearised estimator with the weights identify used (its estimated "
          "spread), under the bound's error model: what the estimated weights cost:\n")
    print("| pattern | runs | ML / bound, control variate TTJ / STJ | Monte-Carlo | linearised, fit's weights |")
    print("|---|---|---|---|---|")
    for name, d in checks.items():
        print(f"| {name} | {d['runs']} | {d['cv'][0]:.3f} ± {d['cv_se'][0]:.3f} / {d['cv'][1]:.3f} ± "
              f"{d['cv_se'][1]:.3f} | {d['mc'][0]:.2f} ± {d['mc_se'][0]:.2f} / {d['mc'][1]:.2f} ± {d['mc_se'][1]:.2f} "
              f"| {d['lin_model'][0]:.3f} / {d['lin_model'][1]:.3f} |")


def rig_rows(args, rom: Rom, lim: RigLimits) -> tuple[list, dict]:
    """The patterns of the rig table and the design times (designs with ``ankle-ocp design``'s defaults)."""
    T = args.duration_s
    enc = design_encoders()
    times = {}
    t0 = time.perf_counter()
    d_pop = design(rom, lim, T, encoders=enc, rom_on="all", safety=None)
    times["one-shot (ROM all)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    d_nom = design(rom, lim, T, encoders=enc, rom_on="nominal")
    times["one-shot (ROM nominal)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    d_first = design(rom, lim, args.first_s, encoders=enc, safety=None)
    times["first stage"] = time.perf_counter() - t0
    rep = fill_duration(paper_pattern(), lim, T)
    grid = largest_grid(20.0, lim, T)
    m = int(round(math.sqrt(len(grid))))
    pats = [("paper (16, as published)", paper_pattern()),
            (f"paper ×{len(rep) // 16} ({T:g} s)", rep),
            (f"grid ±20° {m}×{m} ({T:g} s)", grid),
            ("design one-shot, ROM on all prior points (`--one-shot`)", d_pop.poses_deg),
            ("design one-shot, ROM on nominal only (`--one-shot --rom-on nominal`)", d_nom.poses_deg)]
    return pats, {"first": d_first, "times": times}


def rig_main(args) -> None:
    import json

    rom, lim = Rom(), RigLimits()
    T = args.duration_s
    t_start = time.perf_counter()
    pats, extra = rig_rows(args, rom, lim)
    first = extra["first"]
    saved = {}
    if args.load:
        saved = json.loads(Path(args.load).read_text())
    results = {}

    def wanted(name: str) -> bool:
        return not args.rows or any(key in name for key in args.rows)

    for name, P in pats:
        if not wanted(name):
            continue
        if name in saved:
            results[name] = saved[name]
        else:
            t0 = time.perf_counter()
            results[name] = {"runs": _map(rig_run, [(P, args.seed0 + k) for k in range(args.runs)], args.processes,
                                         args.scheduler),
                             "beyond_rom": rom_excess(P, rom), "pop_inside": population_rom_excess(P, rom)["inside"],
                             "wall_s": time.perf_counter() - t0}
        print(f"  done {name} ({results[name]['wall_s']:.0f} s)", flush=True)
        if args.save:
            Path(args.save).write_text(json.dumps(results))
    seq_name = f"design: sequential, {args.first_s:g} s safe + re-optimised (default workflow)"
    if not wanted(seq_name):
        pass
    elif seq_name in saved:
        results[seq_name] = saved[seq_name]
    else:
        t0 = time.perf_counter()
        runs = _map(rig_sequential_run, [(first, rom, lim, T, args.seed0 + k) for k in range(args.seq_runs)],
                    args.processes, args.scheduler)
        results[seq_name] = {"runs": runs, "pop_inside": math.nan, "wall_s": time.perf_counter() - t0}
    if seq_name in results:
        # each run's second stage was designed for that run's hidden foot: its ROM excess is for its own axes
        results[seq_name]["beyond_rom"] = max(rom_excess_deg(r["axes"], np.asarray(r["poses"]), rom)
                                              for r in results[seq_name]["runs"] if "unreachable" not in r)
        print(f"  done {seq_name} ({results[seq_name]['wall_s']:.0f} s)", flush=True)
        if args.save:
            Path(args.save).write_text(json.dumps(results))
    cont = saved.get(CONT_SEQ_NAME)
    if cont is None and args.cont_runs > 0 and wanted(CONT_SEQ_NAME):
        t0 = time.perf_counter()
        cont = {"runs": _map(rig_sequential_continuous_run, [(T, args.first_s, args.seed0 + k)
                                                             for k in range(args.cont_runs)], args.processes,
                             args.scheduler),
                "wall_s": time.perf_counter() - t0}
        print(f"  done {CONT_SEQ_NAME} ({cont['wall_s']:.0f} s)", flush=True)
    print_rig_tables(results, args, extra, rom, time.perf_counter() - t_start)
    if cont is not None:
        if args.save:
            Path(args.save).write_text(json.dumps({**results, CONT_SEQ_NAME: cont}, default=float))
        print_continuous_rows(cont, results, args)


CONT_SEQ_NAME = "design: sequential, continuous second stage"
CONT_LAG_RIG_S = 0.040
#: the continuous stage is identified by ML as identify does (refit without the rows where a gimbal
#: rests in its count), by ML and by the paper's estimator on every row, all on the same telemetry
#: so that the comparison is paired
CONT_ESTIMATORS = ("ml", "ml-all", "paper-all")


def rig_sequential_continuous_run(budget_s: float, first_s: float, seed: int) -> dict:
    """The sequential workflow with its second stage swept continuously, at this benchmark's hidden
    axes for the seed (truth ± 1°), platform lag 40 ms, both estimators."""
    from benchmarks.continuous_rig import sequential_continuous

    rng, axes = _run_truth(seed)
    r = sequential_continuous(seed, CONT_LAG_RIG_S, budget_s, first_s, hidden_axes=(axes, rng),
                              estimators=CONT_ESTIMATORS)
    if "unreachable" in r:
        return r
    for est in CONT_ESTIMATORS:
        r[est]["err"] = [r[est]["err"]["ttj"], r[est]["err"]["stj"]]
        r[est]["sd"] = [r[est]["sd"]["ttj"], r[est]["sd"]["stj"]]
    return r


def print_continuous_rows(cont: dict, results: dict, args) -> None:
    ok = [r for r in cont["runs"] if "unreachable" not in r]
    ref = rig_summary(results[f"paper ×{len(fill_duration(paper_pattern(), RigLimits(), args.duration_s)) // 16} "
                              f"({args.duration_s:g} s)"]["runs"])
    paper16 = rig_summary(list(results.values())[0]["runs"])
    print(f"\n{CONT_SEQ_NAME}: {len(ok)} runs (+{len(cont['runs']) - len(ok)} skipped), same hidden axes as above, "
          f"platform lag {1e3 * CONT_LAG_RIG_S:g} ms; no bound (correlated rows): reported sandwich sd instead\n")
    print("| pattern | acq s | rows used | paper-est TTJ | paper-est STJ | ML TTJ | ML STJ | ML sd TTJ | ML sd STJ "
          "| RMS/sd TTJ | RMS/sd STJ | × paper ×2 (ML) TTJ, STJ | × paper 16 (ML) TTJ, STJ "
          "| path beyond ROM ° (max, mean) | lag ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    ex = [r["beyond_rom"] for r in ok]
    lags = 1e3 * np.array([r["ml"]["lag_s"] for r in ok])
    pe = np.sqrt(np.mean(np.square([r["paper-all"]["err"] for r in ok]), axis=0))
    variants = [("ml-all", f"{CONT_SEQ_NAME}, every row"), ("ml", "same, resting rows left out (identify's default)")]
    for est, name in variants:
        m = np.sqrt(np.mean(np.square([r[est]["err"] for r in ok]), axis=0))
        sd = np.mean([r[est]["sd"] for r in ok], axis=0)
        print(f"| {name} | {np.mean([r['t_s'] for r in ok]):.1f} | {np.mean([r[est]['used'] for r in ok]):.0f} "
              + (f"| {pe[0]:.3f} | {pe[1]:.3f} " if est == "ml-all" else "| — | — ")
              + f"| {m[0]:.3f} | {m[1]:.3f} | {sd[0]:.3f} | {sd[1]:.3f} | {m[0] / sd[0]:.2f} | {m[1] / sd[1]:.2f} "
              f"| {ref['ml']['rms'][0] / m[0]:.1f}, {ref['ml']['rms'][1] / m[1]:.1f} "
              f"| {paper16['ml']['rms'][0] / m[0]:.1f}, {paper16['ml']['rms'][1] / m[1]:.1f} "
              f"| {max(ex):.2f}, {np.mean(ex):.2f} | {lags.mean():.1f} ± {lags.std(ddof=1) if len(lags) > 1 else 0:.1f} |")
    refit = sum(r["ml"].get("excluded", 0) > 0 for r in ok)
    worst = {e: np.max(np.abs([r[e]["err"] for r in ok]), axis=0) for e, _ in variants}
    print(f"\nThe rows where a gimbal rests were left out in {refit} of {len(ok)} runs. Worst run, TTJ / STJ °: "
          f"every row {worst['ml-all'][0]:.3f} / {worst['ml-all'][1]:.3f}, resting rows left out "
          f"{worst['ml'][0]:.3f} / {worst['ml'][1]:.3f}.")
    print(f"\nSampling error of an RMS over {len(ok)} runs: about ±{100 / math.sqrt(4 * len(ok)):.0f} %.")


def _map(fn, jobs: list[tuple], processes: int, scheduler: str | None = None) -> list:
    """``fn(*job)`` for every job, on the study engine (``ankle_ocp.app.study.engine``: a Dask
    LocalCluster of ``processes`` single-threaded workers, or the cluster at ``scheduler``)."""
    if processes <= 1 and scheduler is None:
        return [fn(*j) for j in jobs]
    import os

    from ankle_ocp.app.study import engine

    # the workers unpickle this script's functions, which import benchmarks.*: the repository on their path
    repo = str(Path(__file__).resolve().parent.parent)
    os.environ["PYTHONPATH"] = os.pathsep.join([repo] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    return engine.run_tasks(fn, [(f"{fn.__name__}-{i}", tuple(j)) for i, j in enumerate(jobs)], None,
                            workers=processes, scheduler=scheduler, label=fn.__name__)


def print_rig_tables(results: dict, args, extra: dict, rom: Rom, wall_s: float) -> None:
    sm = {name: rig_summary(v["runs"]) for name, v in results.items()}
    seq = [v for k, v in results.items() if k.startswith("design: sequential")]
    seq_ok = [r for r in seq[0]["runs"] if "unreachable" not in r] if seq else []
    times = ", ".join(f"{k} {v:.1f} s" for k, v in extra["times"].items())
    if seq_ok:
        times += f", second stage {np.median([r['design_s'] for r in seq_ok]):.1f} s (median)"
    nruns = {sm[k]["runs"] for k in sm}
    print(f"\nTruth {TRUTH_AXES} + U(±{RIG_JITTER_DEG:g}°) per run, SimRig(realtime=False, seed=k) + hil.acquire "
          f"(outward approach), budget "
          f"{args.duration_s:g} s, ROM DF,PF,INV,EV = {rom.df:g},{rom.pf:g},{rom.inv:g},{rom.ev:g}; runs per row "
          f"{sorted(nruns)}; wall time {wall_s / 60:.0f} min. Designs: ankle-ocp design defaults (edge-outward, spread "
          f"{EDGE_SPREAD_START_COUNTS:.3f} count); design times: {times}. Bound at the truth: edge-outward, rest "
          f"offsets marginalised (prior sd {EDGE_COAST_PRIOR_SD_COUNTS:.3f} count as identify), the twin's spread "
          f"per gimbal measured from each row's runs (second table); platform step/√12.\n")
    print("| pattern | n | acq s | bound TTJ ° | bound STJ ° | paper-est TTJ | paper-est STJ | ML TTJ | ML STJ "
          "| paper/bound TTJ | paper/bound STJ | ML/bound TTJ | ML/bound STJ | beyond ROM ° (truth; sequential: "
          "worst run, own axes) | pop. inside |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, s in sm.items():
        b, pe, ml, se = s["bound"], s["paper"]["rms"], s["ml"]["rms"], s["ml"]["rms_rel_se"]
        pop = results[name]["pop_inside"]
        popt = "–" if not math.isfinite(pop) else f"{100 * pop:.0f} %"
        skip = f" (+{s['skipped']} skipped)" if s["skipped"] else ""
        print(f"| {name}{skip} | {s['n']} | {s['t_s']:.1f} | {b[0]:.3f} | {b[1]:.3f} | {pe[0]:.3f} | {pe[1]:.3f} "
              f"| {ml[0]:.3f} | {ml[1]:.3f} | {pe[0] / b[0]:.2f} | {pe[1] / b[1]:.2f} "
              f"| {ml[0] / b[0]:.2f} ± {se[0] * ml[0] / b[0]:.2f} | {ml[1] / b[1]:.2f} ± {se[1] * ml[1] / b[1]:.2f} "
              f"| {results[name]['beyond_rom']:.1f} | {popt} |")
    print("\nML against the bound for this rig (`research.crb_at_rest_offsets`): δ fixed at each run's true rest "
          "offsets, as the Monte-Carlo keeps the twin's coast, and identify's prior pulling δ towards its mean (a "
          "bias, the same in every run; the bound above instead counts the prior's sd as a random draw of the coast):\n")
    print("| pattern | bound (prior marginalised) TTJ / STJ ° | bound for this rig TTJ / STJ ° | ML TTJ / STJ ° "
          "| ML / bound for this rig TTJ | STJ |")
    print("|---|---|---|---|---|---|")
    for name, s in sm.items():
        b, br, ml, se = s["bound"], s["bound_rig"], s["ml"]["rms"], s["ml"]["rms_rel_se"]
        print(f"| {name} | {b[0]:.3f} / {b[1]:.3f} | {br[0]:.3f} / {br[1]:.3f} | {ml[0]:.3f} / {ml[1]:.3f} "
              f"| {ml[0] / br[0]:.2f} ± {se[0] * ml[0] / br[0]:.2f} | {ml[1] / br[1]:.2f} ± {se[1] * ml[1] / br[1]:.2f} |")
    print("\nReported uncertainty (mean sd over the runs, RMS/sd, share of true axes inside the 95 % cones), "
          "χ²/dof, rest spread (counts) estimated by identify (ML) vs the twin's (true, per gimbal), rest "
          "offset δ (true, counts):\n")
    print("| pattern | ML sd TTJ | ML sd STJ | RMS/sd TTJ | RMS/sd STJ | in 95 % TTJ | in 95 % STJ | paper sd TTJ "
          "| paper sd STJ | paper RMS/sd TTJ | paper RMS/sd STJ | χ²/dof ML | spread est. | spread true ψ, θ "
          "| δ true ψ, θ | failed fits |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, s in sm.items():
        ml, pe = s["ml"], s["paper"]
        print(f"| {name} | {ml['sd'][0]:.3f} | {ml['sd'][1]:.3f} | {ml['rms'][0] / ml['sd'][0]:.2f} "
              f"| {ml['rms'][1] / ml['sd'][1]:.2f} | {100 * ml['inside'][0]:.0f} % | {100 * ml['inside'][1]:.0f} % "
              f"| {pe['sd'][0]:.3f} | {pe['sd'][1]:.3f} | {pe['rms'][0] / pe['sd'][0]:.2f} "
              f"| {pe['rms'][1] / pe['sd'][1]:.2f} | {ml['chi2dof']:.2f} | {ml['spread']:.3f} "
              f"| {s['true_spread'][0]:.3f}, {s['true_spread'][1]:.3f} "
              f"| {s['true_delta'][0]:.3f}, {s['true_delta'][1]:.3f} | {ml['failed']} / {pe['failed']} |")
    print("\nThe bound under other measurement models (same poses, same runs): rest offsets δ known, δ "
          "estimated without a prior, and uniform quantisation (the offline table's model); ML RMS for reference:\n")
    print("| pattern | δ known TTJ | δ known STJ | δ + prior (table) TTJ | STJ | δ no prior TTJ | STJ "
          "| uniform TTJ | uniform STJ | ML TTJ | ML STJ |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, s in sm.items():
        v = [s["bound_known"], s["bound"], s["bound_noprior"], s["bound_uniform"], s["ml"]["rms"]]
        print(f"| {name} | " + " | ".join(f"{x[0]:.3f} | {x[1]:.3f}" for x in v) + " |")
    ref = list(sm.values())[0]
    print("\nImprovement of the ML RMS error over the published paper pattern on the rig (TTJ, STJ; bound in "
          "brackets):")
    for name, s in list(sm.items())[1:]:
        print(f"  {name}: {ref['ml']['rms'][0] / s['ml']['rms'][0]:.1f}x, {ref['ml']['rms'][1] / s['ml']['rms'][1]:.1f}x"
              f"  ({ref['bound'][0] / s['bound'][0]:.1f}x, {ref['bound'][1] / s['bound'][1]:.1f}x)")
    n = min(nruns)
    print(f"\nSampling error of an RMS over {n} runs of a 2-dof error: about ±{100 / math.sqrt(4 * n):.0f} %.")
    print_repeatable_rest(results)
    print_linear_check(results)


def rom_tradeoff_main(args) -> None:
    """How much ROM excess buys how much STJ: designs with the ROM widened by ``e`` degrees on each of
    DF, PF, INV, EV, their bound at the truth (twin's rest model, spread EDGE_COAST_SD_COUNTS) against
    the paper pattern's, and how far they go beyond the *normal* ROM (truth; population)."""
    from identification.sequential import redesign_for_prior
    from identification.fisher import AxisPrior

    rom0, lim, T = Rom(), RigLimits(), args.duration_s
    enc = TwinEncoders(rest="edge-outward")
    paper = crb(TRUTH_AXES, paper_pattern(), enc)
    denc = design_encoders()
    first = design(rom0, lim, args.first_s, encoders=denc)
    # sequential with an idealised first estimate: the truth, sd 0.25° (inflated ×2 as the CLI does)
    est = AxisPrior(TRUTH_AXES, (0.5, 0.5, 0.5, 0.5))
    print(f"Truth {TRUTH_AXES}; bound at the truth with the twin's rest model (spread {EDGE_COAST_SD_COUNTS} count, "
          f"δ marginalised); paper pattern (same acquisition): TTJ {paper.ttj_sd_deg:.3f}°, STJ {paper.stj_sd_deg:.3f}°; "
          f"'beyond' and 'pop.' against the normal ROM {rom0.df:g}/{rom0.pf:g}/{rom0.inv:g}/{rom0.ev:g}\n")
    print("| design | ROM allowed (DF/PF/INV/EV) | n | bound TTJ ° | bound STJ ° | × paper TTJ | × paper STJ "
          "| beyond normal ROM ° (truth) | pop. inside normal ROM | pop. 95th pct excess ° (inf: unreachable) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind, widen in [("one-shot, ROM on all", e) for e in args.widen] + \
                       [("one-shot, ROM on nominal", e) for e in args.widen] + \
                       [("sequential (first estimate = truth ± 0.25°)", e) for e in args.widen]:
        rom = Rom(rom0.df + widen, rom0.pf + widen, rom0.inv + widen, rom0.ev + widen)
        if kind.startswith("sequential"):
            d2 = redesign_for_prior(est, first.poses_deg, T - first.total_s, rom, lim, denc, start_deg=(0.0, 0.0),
                                    safe=False)
            P = np.vstack([first.poses_deg, d2.poses_deg])
        else:
            P = design(rom, lim, T, encoders=denc, rom_on="all" if "all" in kind else "nominal").poses_deg
        b = crb(TRUTH_AXES, P, enc)
        pop = population_rom_excess(P, rom0)
        pop_t = "–" if kind.startswith("sequential") else f"{100 * pop['inside']:.0f} %"
        p95 = "–" if kind.startswith("sequential") else f"{pop['p95_deg']:.1f}"
        if not kind.startswith("sequential") and pop["unreachable"] > 0:
            p95 += f" ({100 * pop['unreachable']:.0f} % cannot reach every pose)"
        print(f"| {kind} | +{widen:g}° ({rom.df:g}/{rom.pf:g}/{rom.inv:g}/{rom.ev:g}) | {len(P)} | {b.ttj_sd_deg:.3f} "
              f"| {b.stj_sd_deg:.3f} | {paper.ttj_sd_deg / b.ttj_sd_deg:.1f} | {paper.stj_sd_deg / b.stj_sd_deg:.1f} "
              f"| {rom_excess(P, rom0):.1f} | {pop_t} | {p95} |", flush=True)


def product_session_run(budget_s: float, first_s: float, seed: int) -> dict:
    """One ``ankle-ocp session`` (the product's pipeline) on ``SimRig(seed=seed)`` with this seed's
    hidden axes: ML errors against them, reported sd and cones, samples, acquisition time."""
    import tempfile

    from ankle_ocp.app.pipeline import RigSpec, SessionRequest, session

    rng, axes = _run_truth(seed)
    with tempfile.TemporaryDirectory(prefix="bench-session-") as d:
        spec = RigSpec("sim", axes, "right", sim_fast=True, sim_seed=seed, state_dir=f"{d}/state",
                       home_first=lambda text: True)
        res = session(SessionRequest(f"{d}/DIR", spec, Rom(), budget_s, first_s))
        if res.stop is not None:
            return {"axes": axes, "stopped": f"stage {res.stop.index}: {res.stop.reason}"}
        ident = res.identification
        poses = np.vstack([np.column_stack([a.session.psi_deg, a.session.theta_deg]) for a in res.acquisitions])
        return {"axes": axes, "err": list(errors(ident, PatientModel(*axes))),
                "sd": [ident.sd_deg["ttj"], ident.sd_deg["stj"]], "ci": [ident.ci95_deg["ttj"], ident.ci95_deg["stj"]],
                "n": int(ident.n_samples), "acq_s": sum(a.duration_s for a in res.acquisitions),
                "beyond_rom": rom_excess_deg(axes, poses, Rom())}


def product_main(args) -> None:
    """The product's one-shot design and its session at this benchmark's seeds (``--product``)."""
    import json

    from ankle_ocp.app.pipeline import DesignRequest, design as product_design

    rom, T = Rom(), args.duration_s
    saved = json.loads(Path(args.load).read_text()) if args.load else {}
    t0 = time.perf_counter()
    one = product_design(DesignRequest(rom=rom, duration_s=T, one_shot=True)).design.poses_deg
    name = "ankle-ocp design --one-shot (its defaults: the population rule)"
    results = {name: saved.get(name) or {"runs": _map(rig_run, [(one, args.seed0 + k) for k in range(args.runs)],
                                                      args.processes, args.scheduler),
                                         "beyond_rom": rom_excess(one, rom),
                                         "pop_inside": population_rom_excess(one, rom)["inside"]}}
    print(f"  done {name} ({time.perf_counter() - t0:.0f} s)", flush=True)
    seq = "ankle-ocp session (the product pipeline)"
    results[seq] = saved.get(seq) or {"runs": _map(product_session_run, [(T, args.first_s, args.seed0 + k)
                                                                         for k in range(args.seq_runs)],
                                                   args.processes, args.scheduler)}
    print(f"  done {seq} ({time.perf_counter() - t0:.0f} s)", flush=True)
    if args.save:
        Path(args.save).write_text(json.dumps(results, default=float))
    print(f"\nThe product at seeds {args.seed0}-{args.seed0 + args.runs - 1}, truth {TRUTH_AXES} ± {RIG_JITTER_DEG:g}°, "
          f"{T:g} s, ROM {rom.text()} (ML):\n")
    print("| pattern | runs (stopped) | n | acq s | ML TTJ ° | ML STJ ° | ML sd TTJ / STJ ° | RMS/sd TTJ / STJ "
          "| in 95 % cone TTJ / STJ | beyond ROM ° (truth, worst) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for label, r in results.items():
        runs = r["runs"]
        rig_row = any("ml" in x for x in runs)          # a pattern acquired as the rows above, else a session
        ok = [x for x in runs if "err" in (x["ml"] if rig_row and "ml" in x else x)]
        if not ok:
            why = next((x["ml"].get("failed") if "ml" in x else x.get("stopped", "") for x in runs), "")
            print(f"| {label} | 0 ({len(runs)}: {why.split(':')[0]}) | | | | | | | | |", flush=True)
            continue
        if rig_row:
            err, sd, ci = (np.array([x["ml"][k] for x in ok]) for k in ("err", "sd", "ci"))
            n, acq, beyond = np.mean([len(x["poses"]) for x in ok]), np.mean([x["t_s"] for x in ok]), r["beyond_rom"]
        else:
            err, sd, ci = (np.array([x[k] for x in ok]) for k in ("err", "sd", "ci"))
            n, acq = np.mean([x["n"] for x in ok]), np.mean([x["acq_s"] for x in ok])
            beyond = max(x["beyond_rom"] for x in ok)
        rms, sdr = np.sqrt(np.mean(err ** 2, axis=0)), np.sqrt(np.mean(sd ** 2, axis=0))
        inside = np.mean(err <= ci, axis=0)
        print(f"| {label} | {len(ok)} ({len(runs) - len(ok)}) | {n:.0f} | {acq:.1f} | {rms[0]:.3f} | {rms[1]:.3f} "
              f"| {sdr[0]:.3f} / {sdr[1]:.3f} | {rms[0] / sdr[0]:.2f} / {rms[1] / sdr[1]:.2f} "
              f"| {100 * inside[0]:.0f} / {100 * inside[1]:.0f} % | {beyond:.2f} |", flush=True)
    for label, r in results.items():
        for x in r["runs"]:
            why = x.get("stopped") or (x.get("ml") or {}).get("failed") or ""
            if why:
                print(f"  {label}: {why[:300]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100, help="rig Monte-Carlo runs per fixed pattern (default 100)")
    ap.add_argument("--seq-runs", type=int, default=None, help="rig runs of the sequential row (default --runs)")
    ap.add_argument("--first-s", type=float, default=15.0, help="first stage of the sequential row, s (default 15)")
    ap.add_argument("--seed0", type=int, default=0, help="first SimRig seed (default 0)")
    ap.add_argument("--rows", action="append", default=[], metavar="TEXT",
                    help="only the rows whose name contains TEXT (repeatable; e.g. --rows grid --rows nominal "
                         "--seed0 100: a second, independent set of runs of those rows)")
    ap.add_argument("--cont-runs", type=int, default=30,
                    help="rig runs of the sequential row with a continuous second stage (default 30; 0: skip)")
    ap.add_argument("--processes", type=int, default=2,
                    help="Dask worker processes of the local cluster (default 2; 1: a plain loop)")
    ap.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="run on this Dask cluster instead")
    ap.add_argument("--save", default=None, help="write the per-run results (JSON) after each row")
    ap.add_argument("--load", default=None, help="reuse the rows of a --save file (only print)")
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="10 runs per row (offline: 10 trials, 5 sequential)")
    ap.add_argument("--offline", action="store_true",
                    help="the offline table instead: simulated sessions, uniform quantisation (isolates the estimator)")
    ap.add_argument("--trials", type=int, default=100, help="--offline / --continuous: trials per row")
    ap.add_argument("--seq-trials", type=int, default=30, help="--offline: trials of the sequential row")
    ap.add_argument("--continuous", action="store_true",
                    help="only the continuous-acquisition comparison (one-shot design stop-and-go vs 100 Hz sweep)")
    ap.add_argument("--rom-tradeoff", action="store_true",
                    help="bounds only: designs with the ROM widened by --widen degrees vs their excess beyond the ROM")
    ap.add_argument("--widen", type=float, nargs="+", default=[0.0, 2.5, 5.0, 10.0, 15.0])
    ap.add_argument("--product", action="store_true",
                    help="the product at the same seeds: design --one-shot's defaults, and the ankle-ocp session pipeline")
    args = ap.parse_args()
    if args.quick:
        args.runs, args.trials, args.seq_trials, args.cont_runs = 10, 10, 5, 4
    if args.seq_runs is None:
        args.seq_runs = args.runs
    if args.product:
        product_main(args)
    elif args.continuous:
        continuous_main(args)
    elif args.rom_tradeoff:
        rom_tradeoff_main(args)
    elif args.offline:
        offline_main(args)
    else:
        rig_main(args)


if __name__ == "__main__":
    main()
