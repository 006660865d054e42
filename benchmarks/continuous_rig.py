"""Continuous acquisition on the simulated rig against stop-and-go, at the same time budget.

    .venv/bin/python benchmarks/continuous_rig.py [--runs 10] [--budget-s 60] [--lag-ms 40] [--design PATTERN.csv]

Every run k is a ``SimRig(realtime=False, seed=k, platform_lag_s=lag)`` (simulated clock; the seed
draws the friction of each worm gear), with the paper's encoders and the platform encoder reading
``--lag-ms`` late, and the hidden axes and pattern shift of ``benchmarks/rig_acquisition.py`` for
that seed (nominal (12, 75, 38, 26) + U(±4°) per angle; the pattern shifted by up to ± half a
count). The redesigned second stages are made without the population rule (``safe=False``, as
measured before it; ``benchmarks/design_safety.py`` measures the rule). Rows, each within
``--budget-s`` of acquisition:

a. the paper's method: its 16-pose pattern repeated (serpentine) as often as fits the budget
   (``benchmarks.research.fill_duration``), stop-and-go (``hil.acquire``), ``--estimator paper``;
b. the same sessions, ML;
c. a designed pattern (``ankle-ocp design --duration-s BUDGET --one-shot``, generated once into
   ``--design``), stop-and-go, ML;
d. the same designed poses swept continuously forward/back/forward as far as fits the budget
   (``hil.continuous.acquire_continuous``), every 100 Hz telemetry row recorded; ``identify`` on
   the continuous session (lag estimated and compensated, rest offsets, sandwich sd);
e. the sessions of (d) identified with the lag taken as 0 (no compensation), for reference;
f. sequential, continuous second stage: the safe 15 s first pattern of ``ankle-ocp design``
   stop-and-go on the rig, identified (ML); ``design --model --session`` for the rest of the
   budget (same safety criterion, the prior now the patient's estimate); those poses swept
   continuously on the same rig for the rest of the budget; ``identify`` on that continuous
   session alone (the first stage only chooses the poses).

Every continuous fit uses every row (``identification.continuous``: global search on 300 spread
rows, polished on all). ``--processes`` runs the seeds in parallel (default 2).

Columns: runs (skipped: the hidden foot could not take some pose), simulated acquisition time,
samples used, per axis the RMS of the true error over runs, the mean reported sd and their ratio
(1 = honest), the lag estimate (mean ± sd over runs) and the RMS relative to row (a).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ankle_ocp.app.study.engine import run_tasks  # noqa: E402
from ankle_ocp.model import PatientModel  # noqa: E402
from benchmarks.rig_acquisition import NOMINAL, axis_errors, shifted, sim_acquire  # noqa: E402
from ankle_ocp.encoders import EDGE_SPREAD_START_COUNTS, EncoderModel  # noqa: E402
from ankle_ocp.formats.pattern import paper_pattern, read_pattern_csv  # noqa: E402
from hil.sim_rig import SimRig  # noqa: E402
from ankle_ocp.limits import RigLimits  # noqa: E402

JITTER_DEG = 4.0
DEFAULT_DESIGN = Path("/tmp/ankle-ocp-benchmarks")


def hidden(seed: int) -> tuple[tuple, np.random.Generator]:
    """The hidden axes of run ``seed`` and the generator for its pattern shift (rig_acquisition's)."""
    rng = np.random.default_rng(10_000 + seed)
    return tuple(np.array(NOMINAL) + rng.uniform(-JITTER_DEG, JITTER_DEG, 4)), rng


def design_pattern(path: Path | None, budget_s: float) -> Path:
    """The one-shot design for the budget: ``path`` if given, else generated once into /tmp."""
    if path is not None:
        return path
    out = DEFAULT_DESIGN / f"design-{budget_s:g}s-one-shot.csv"
    import identification.design as design_module

    # a pattern older than the design code is stale (it would not follow the current rules)
    if not out.exists() or out.stat().st_mtime < Path(design_module.__file__).stat().st_mtime:
        out.parent.mkdir(parents=True, exist_ok=True)
        print(f"  generating {out} (ankle-ocp design --one-shot)", file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "ankle_ocp", "design", "--duration-s", f"{budget_s:g}", "--one-shot",
                        "--out", str(out), "--force"], check=True, stdout=subprocess.DEVNULL)
    return out


def stop_and_go(pattern: np.ndarray, seed: int, lag_s: float, estimators: tuple[str, ...]) -> dict:
    from identification.fit import identify

    axes, rng = hidden(seed)
    rig = SimRig(sim_axes=axes, realtime=False, seed=seed, platform_lag_s=lag_s)
    a = sim_acquire(shifted(pattern, rng), seed, axes, rig=rig)
    if a["unreachable"]:
        return {"unreachable": True}
    s = a["session"]
    enc = EncoderModel.for_session(s.comments)
    out = {"t_s": a["t_s"], "n": s.n}
    for est in estimators:
        res = identify(s, enc, estimator=est)
        out[est] = {"err": axis_errors(res.model, PatientModel(*axes)), "sd": dict(res.sd_deg)}
    return out


def _sweep(rig: SimRig, poses: np.ndarray, **kw):
    """``acquire_continuous`` on ``rig``; None where the hidden foot could not take a pose (the
    twin's gimbal stalled against it and the sweep stopped)."""
    from hil.continuous import acquire_continuous
    from hil.executor import RunAborted

    try:
        return acquire_continuous(rig, poses, None, echo=None, **kw)
    except RunAborted:
        if not rig.truth()["stopped"]:
            raise
        return None


def continuous(poses: np.ndarray, seed: int, lag_s: float, budget_s: float) -> dict:
    from identification.continuous import identify_continuous, telemetry_from_session

    axes, rng = hidden(seed)
    rig = SimRig(sim_axes=axes, realtime=False, seed=seed, platform_lag_s=lag_s)
    s = _sweep(rig, shifted(poses, rng), duration_s=budget_s)
    if s is None:
        return {"unreachable": True}
    tm = telemetry_from_session(s)
    truth = PatientModel(*axes)
    out = {"t_s": float(s.t_s[-1]), "n": s.n}
    for key, lag in (("ml", None), ("raw", 0.0)):
        r = identify_continuous(tm, lag_s=lag)
        res, acq = r["identification"], r["identification"].model.extra["fit"]["acquisition"]
        out[key] = {"err": axis_errors(res.model, truth), "sd": dict(res.sd_deg), "lag_s": acq["lag_s"],
                    "lag_sd_s": acq.get("lag_sd_s"), "used": acq["rows_used"],
                    "sd_independent": acq["independent_rows_sd_deg"]}
    return out


def path_rom_excess(poses: np.ndarray, axes, lim: RigLimits) -> float:
    """Largest excursion (deg) beyond the default ROM of the hidden foot along the whole swept path
    (every 50 ms of it), not only at the poses: the sweep does not stop at them."""
    from ankle_ocp.rom import Rom
    from identification.path_safety import path_rom_excess_deg

    return path_rom_excess_deg(poses, lim, Rom(), axes)


def sequential_continuous(seed: int, lag_s: float, budget_s: float, first_s: float = 15.0, hidden_axes=None,
                          estimators: tuple[str, ...] = ("ml",)) -> dict:
    """Row (f): safe first stage stop-and-go, redesign for the patient, the rest swept continuously.

    ``hidden_axes`` ((axes, rng) for the pattern shifts): default this benchmark's :func:`hidden`;
    ``estimators``: the continuous session is identified with each (the lag estimated once, by ML)."""
    from hil.continuous import fill_sweep
    from identification.continuous import MAX_REST_WEIGHT, identify_continuous, telemetry_from_session
    from ankle_ocp.rom import Rom
    from identification.design import design
    from identification.fit import identify
    from identification.sequential import prior_from_identification, redesign_for_prior

    lim, rom = RigLimits(), Rom()
    enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=EDGE_SPREAD_START_COUNTS)  # design's default
    first = _first_stage(first_s)
    axes, rng = hidden_axes if hidden_axes is not None else hidden(seed)
    truth = PatientModel(*axes)
    rig = SimRig(sim_axes=axes, realtime=False, seed=seed, platform_lag_s=lag_s)
    a1 = sim_acquire(shifted(first, rng), seed, axes, rig=rig)
    if a1["unreachable"]:
        return {"unreachable": True}
    s1 = a1["session"]
    id1 = identify(s1)
    rest_s = budget_s - a1["t_s"]
    d2 = redesign_for_prior(prior_from_identification(id1), np.column_stack([s1.psi_deg, s1.theta_deg]), rest_s,
                            rom, lim, enc, start_deg=(0.0, 0.0), safe=False)
    poses = shifted(d2.poses_deg, rng)
    s2 = _sweep(rig, poses, duration_s=rest_s, zero=False)
    if s2 is None:
        return {"unreachable": True}
    tm = telemetry_from_session(s2)
    out = {"t_s": a1["t_s"] + float(s2.t_s[-1]), "n": s2.n, "axes": axes,
           "beyond_rom": path_rom_excess(fill_sweep(poses, lim, rest_s), axes, lim),
           "first": axis_errors(id1.model, truth)}
    lag = None
    for est in estimators:
        # "ml", "paper": identify's default (refit without the rows where a gimbal rests);
        # "ml-all", "paper-all": every row kept
        every = est.endswith("-all")
        r = identify_continuous(tm, lag_s=lag, estimator=est.removesuffix("-all"),
                                max_rest_weight=None if every else MAX_REST_WEIGHT)
        res, acq = r["identification"], r["identification"].model.extra["fit"]["acquisition"]
        lag = acq["lag_s"] if lag is None else lag
        out[est] = {"err": axis_errors(res.model, truth), "sd": dict(res.sd_deg), "lag_s": acq["lag_s"],
                    "lag_sd_s": acq.get("lag_sd_s"), "used": acq["rows_used"],
                    "excluded": acq["rest_rows_excluded"], "sd_independent": acq["independent_rows_sd_deg"]}
    return out


_FIRST: dict = {}


def _first_stage(first_s: float) -> np.ndarray:
    """The safe first pattern (``ankle-ocp design``'s stage 1), designed once per process."""
    from ankle_ocp.rom import Rom
    from identification.design import design

    if first_s not in _FIRST:
        enc = EncoderModel.paper(rest="edge-outward", edge_coast_sd_counts=EDGE_SPREAD_START_COUNTS)
        _FIRST[first_s] = design(Rom(), RigLimits(), first_s, encoders=enc).poses_deg
    return _FIRST[first_s]


def _one_seed(job) -> dict:
    k, paper, designed, lag, budget = job
    cont = continuous(designed, k, lag, budget)
    if "unreachable" not in cont:
        cont["beyond_rom"] = path_rom_excess(designed, hidden(k)[0], RigLimits())
    return {"paper": stop_and_go(paper, k, lag, ("paper", "ml")), "design": stop_and_go(designed, k, lag, ("ml",)),
            "cont": cont, "seq": sequential_continuous(k, lag, budget)}


def summary(runs: list[dict], key: str) -> dict:
    ok = [r for r in runs if "unreachable" not in r]
    out = {"runs": len(ok), "skipped": len(runs) - len(ok), "t_s": float(np.mean([r["t_s"] for r in ok])),
           "used": float(np.mean([r[key].get("used", r["n"]) for r in ok])), "recorded": float(np.mean([r["n"] for r in ok]))}
    for ax in ("ttj", "stj"):
        err = np.array([r[key]["err"][ax] for r in ok])
        sd = np.array([r[key]["sd"][ax] for r in ok])
        out[ax] = (float(np.sqrt(np.mean(err ** 2))), float(np.mean(sd)))
        if "sd_independent" in ok[0][key]:
            out[ax + "_indep"] = float(np.mean([r[key]["sd_independent"][ax] for r in ok]))
    if "lag_s" in ok[0][key]:
        lags = np.array([r[key]["lag_s"] for r in ok])
        out["lag"] = (float(lags.mean()), float(lags.std(ddof=1)) if len(lags) > 1 else 0.0)
        sds = [r[key]["lag_sd_s"] for r in ok if r[key]["lag_sd_s"] is not None]
        out["lag_sd_reported"] = float(np.mean(sds)) if sds else float("nan")
    return out


def main(argv=None) -> int:
    from benchmarks.research import fill_duration

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--budget-s", type=float, default=60.0)
    ap.add_argument("--lag-ms", type=float, default=40.0, help="platform encoder lag of the twin (default 40 ms)")
    ap.add_argument("--design", type=Path, default=None,
                    help="designed pattern (default: ankle-ocp design --one-shot, generated once into /tmp)")
    ap.add_argument("--processes", type=int, default=2,
                    help="seeds run in parallel on a local Dask cluster of this many workers (default 2)")
    ap.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="run the seeds on this Dask cluster")
    args = ap.parse_args(argv)
    lim, lag = RigLimits(), args.lag_ms / 1000.0
    paper = fill_duration(paper_pattern(), lim, args.budget_s)
    design_path = design_pattern(args.design, args.budget_s)
    designed = read_pattern_csv(design_path)
    t0 = time.perf_counter()
    jobs = [(k, paper, designed, lag, args.budget_s) for k in range(args.runs)]
    if args.processes > 1 or args.scheduler:           # the project's engine (dask), not a pool of our own
        per_seed = run_tasks(_one_seed, [(f"seed-{j[0]}", (j,)) for j in jobs], None, workers=args.processes,
                             scheduler=args.scheduler, label="seeds")
    else:
        per_seed = [_one_seed(j) for j in jobs]
    sg_paper, sg_design = [r["paper"] for r in per_seed], [r["design"] for r in per_seed]
    cont, seq = [r["cont"] for r in per_seed], [r["seq"] for r in per_seed]
    wall = time.perf_counter() - t0
    rows = [(f"(a) paper ×{len(paper) // 16} stop-and-go, --estimator paper", summary(sg_paper, "paper")),
            ("(b) same sessions, ML", summary(sg_paper, "ml")),
            (f"(c) design ({len(designed)} poses) stop-and-go, ML", summary(sg_design, "ml")),
            ("(d) same poses continuous, ML, lag estimated", summary(cont, "ml")),
            ("(e) = (d), lag not compensated", summary(cont, "raw")),
            ("(f) sequential: 15 s safe stop-and-go, re-optimised poses swept continuously, ML", summary(seq, "ml"))]
    ref = rows[0][1]
    print(f"\nSimRig (realtime=False), paper encoders, platform lag {args.lag_ms:g} ms, budget {args.budget_s:g} s, "
          f"hidden axes {NOMINAL} ± {JITTER_DEG:g}° per run; design {design_path}; {wall:.0f} s wall\n")
    print("| acquisition | runs | acq. s | samples used | TTJ RMS ° | TTJ sd ° | ratio | STJ RMS ° | STJ sd ° | ratio "
          "| lag ms (mean ± sd) | RMS / (a) TTJ, STJ |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, sm in rows:
        (rt, st), (rs, ss) = sm["ttj"], sm["stj"]
        used = f"{sm['used']:.0f}" + (f" of {sm['recorded']:.0f}" if sm["recorded"] != sm["used"] else "")
        lagtxt = f"{1e3 * sm['lag'][0]:.1f} ± {1e3 * sm['lag'][1]:.1f}" if "lag" in sm and sm["lag"][0] else "–"
        skipped = f" (+{sm['skipped']} skipped)" if sm["skipped"] else ""
        print(f"| {name} | {sm['runs']}{skipped} | {sm['t_s']:.1f} | {used} | {rt:.3f} | {st:.3f} | {rt / st:.2f} "
              f"| {rs:.3f} | {ss:.3f} | {rs / ss:.2f} | {lagtxt} | {rt / ref['ttj'][0]:.2f}, {rs / ref['stj'][0]:.2f} |")
    for name, runs in (("(d)", cont), ("(f)", seq)):
        ex = [r["beyond_rom"] for r in runs if "unreachable" not in r]
        print(f"{name}: largest excursion beyond the default ROM along the swept path (hidden foot): "
              f"max {max(ex):.2f}°, mean {np.mean(ex):.2f}° over {len(ex)} runs")
    fe = np.array([[r["first"]["ttj"], r["first"]["stj"]] for r in seq if "unreachable" not in r])
    print(f"(f): first-stage estimate RMS TTJ {np.sqrt(np.mean(fe[:, 0] ** 2)):.3f}°, "
          f"STJ {np.sqrt(np.mean(fe[:, 1] ** 2)):.3f}°")
    d = rows[3][1]
    print(f"\n(d): reported lag sd {1e3 * d['lag_sd_reported']:.2f} ms (mean); independent-rows (Gauss-Newton) sd "
          f"TTJ {d['ttj_indep']:.3f}°, STJ {d['stj_indep']:.3f}° against the sandwich sd {d['ttj'][1]:.3f}°, "
          f"{d['stj'][1]:.3f}°")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
