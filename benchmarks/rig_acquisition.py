"""Is the uncertainty of a rig-acquired session honest? Monte-Carlo over SimRig acquisitions.

    .venv/bin/python benchmarks/rig_acquisition.py [--runs 40] [--pattern paper --pattern grid:15:5 ...]
                                                  [--approach as-commanded|...] [--model ...]

Each run: a SimRig on the simulated clock (``realtime=False``) with its own ``seed`` (friction
spread), its own hidden axes (nominal (12, 75, 38, 26) plus uniform ±4° on each angle) and the
pattern shifted as a whole by up to ± half a gimbal count, ``hil.acquire.acquire`` over it, then ``identify`` with the
measurement model the session's comments name. Runs in which the hidden foot cannot take some pose
(the twin's gimbal then stalls against the foot and the acquisition stops: not a measurement-model
question) are left out and counted as skipped. Reported per axis: the empirical RMS of the true
axis error, the mean predicted ``sd_deg``, their ratio, and the fraction of true axes inside the
95 % cones; also the mean χ²/dof and the true rest error of the gimbals (reading − true, counts).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ankle_ocp.model import PatientModel, axis_angle_between_deg  # noqa: E402
from hil.acquire import acquire  # noqa: E402
from hil.executor import RunAborted  # noqa: E402
from ankle_ocp.formats.pattern import parse_pattern  # noqa: E402
from hil.sim_rig import SimRig  # noqa: E402

NOMINAL = (12.0, 75.0, 38.0, 26.0)


def sim_acquire(pattern: np.ndarray, seed: int, axes, acquire_kw: dict | None = None, rig: SimRig | None = None
                ) -> dict:
    """One ``hil.acquire.acquire`` of ``pattern`` on ``SimRig(sim_axes=axes, realtime=False, seed=seed)``
    (or on ``rig``, e.g. a second session on the same rig). Returns the session, the true reading
    error at each sample (reading − true, counts, (n, 3) ψ, θ, φ), the pose the hidden foot could not
    take (``unreachable``: its index, the acquisition stopped there on a stall; else empty; the
    session is then None) and the simulated time the acquisition took."""
    rig = rig if rig is not None else SimRig(sim_axes=axes, realtime=False, seed=seed)
    rest = []

    def on(i, tm):
        t = rig.truth()
        rest.append(((tm.psi_deg - t["psi"]) / 0.25, (tm.theta_deg - t["theta"]) / 0.25,
                     (tm.phi_deg - t["phi"]) / (360 / 4096)))

    t0 = rig.sim_time
    try:
        s = acquire(rig, pattern, None, on_sample=on, echo=None, **(acquire_kw or {}))
    except RunAborted:
        if not rig.truth()["stopped"]:        # stopped for another reason than the foot: a real failure
            raise
        return {"session": None, "rest": np.array(rest).reshape(-1, 3), "unreachable": [len(rest)],
                "t_s": rig.sim_time - t0, "rig": rig}
    return {"session": s, "rest": np.array(rest).reshape(-1, 3), "unreachable": [],
            "t_s": rig.sim_time - t0, "rig": rig}


def shifted(pattern: np.ndarray, rng: np.random.Generator, shift_counts: float = 0.5) -> np.ndarray:
    """The whole pattern shifted by up to ±shift_counts gimbal counts: where the commands fall
    inside the encoder cells changes from run to run (a designed pattern's poses fall anywhere)."""
    return pattern + rng.uniform(-shift_counts, shift_counts, 2) * 0.25


def one_run(pattern: np.ndarray, seed: int, acquire_kw: dict | None = None, jitter_deg: float = 4.0,
            encoders=None, shift_counts: float = 0.5) -> dict:
    from identification.fit import identify

    rng = np.random.default_rng(10_000 + seed)
    axes = tuple(np.array(NOMINAL) + rng.uniform(-jitter_deg, jitter_deg, 4))
    a = sim_acquire(shifted(pattern, rng, shift_counts), seed, axes, acquire_kw)
    if a["unreachable"]:
        return {"unreachable": a["unreachable"]}
    s = a["session"]
    if encoders is None:
        from ankle_ocp.encoders import EncoderModel
        enc = EncoderModel.for_session(s.comments)
    else:
        enc = encoders
    res = identify(s, enc)
    truth = PatientModel(*axes)
    e = axis_errors(res.model, truth)
    fit = res.model.extra["fit"]
    return {"err": e, "sd": dict(res.sd_deg), "ci": dict(res.ci95_deg), "chi2dof": fit["chi2"] / fit["dof"],
            "rest": a["rest"], "t_s": a["t_s"]}


def axis_errors(model: PatientModel, truth: PatientModel) -> dict:
    """Angle (deg) between the identified and the true TTJ and STJ axes."""
    return {"ttj": axis_angle_between_deg(model.ttj_axis(), truth.ttj_axis()),
            "stj": axis_angle_between_deg(model.stj_axis(), truth.stj_axis())}


def rest_spread(rest_counts: np.ndarray, session) -> tuple[np.ndarray, np.ndarray]:
    """True rest offset δ_g and spread around it (counts, per gimbal) of one outward-approach
    acquisition: mean and sd of s_i·(reading − true) with s_i the entry side of each sample."""
    from ankle_ocp.encoders import EncoderModel

    enc = EncoderModel.paper(rest="edge-outward")
    sg = enc.rest_signs(np.column_stack([session.psi_deg, session.theta_deg, session.phi_deg]))
    x = sg * rest_counts[:, :2]
    return x.mean(axis=0), x.std(axis=0, ddof=1)


def summarise(runs: list[dict]) -> dict:
    skipped = sum("unreachable" in r for r in runs)
    runs = [r for r in runs if "unreachable" not in r]
    out = {"n": len(runs), "skipped": skipped, "chi2dof": float(np.mean([r["chi2dof"] for r in runs]))}
    for k in ("ttj", "stj"):
        err = np.array([r["err"][k] for r in runs])
        sd = np.array([r["sd"][k] for r in runs])
        ci = np.array([r["ci"][k] for r in runs])
        out[k] = {"rms": float(np.sqrt(np.mean(err ** 2))), "sd": float(np.mean(sd)),
                  "ratio": float(np.sqrt(np.mean(err ** 2)) / np.mean(sd)), "inside": float(np.mean(err <= ci))}
    rest = np.vstack([r["rest"] for r in runs])
    out["rest_rms_counts"] = np.sqrt(np.mean(rest ** 2, axis=0)).tolist()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--pattern", action="append", default=None)
    ap.add_argument("--approach", default=None, help="hil.acquire approach strategy (default: acquire's default)")
    ap.add_argument("--shift-counts", type=float, default=0.5,
                    help="random shift of the whole pattern per run, ± gimbal counts (default 0.5)")
    ap.add_argument("--model", default=None, help="override the measurement model: uniform|<name>")
    args = ap.parse_args(argv)
    pats = args.pattern or ["paper", "grid:15:5"]
    kw = {} if args.approach is None else {"approach": args.approach}
    enc = None
    if args.model == "uniform":
        from ankle_ocp.encoders import EncoderModel
        enc = EncoderModel.paper()
    print("| pattern | approach | model | runs | acq s | TTJ RMS ° | TTJ sd ° | ratio | in 95 % | STJ RMS ° | STJ sd ° "
          "| ratio | in 95 % | χ²/dof | rest RMS ψ, θ, φ (counts) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for spec in pats:
        pat = parse_pattern(spec)
        t0 = time.perf_counter()
        runs = [one_run(pat, seed, kw, encoders=enc, shift_counts=args.shift_counts) for seed in range(args.runs)]
        sm = summarise(runs)
        tt, st = sm["ttj"], sm["stj"]
        skipped = f" (+{sm['skipped']} skipped)" if sm["skipped"] else ""
        rr = ", ".join(f"{x:.3f}" for x in sm["rest_rms_counts"])
        print(f"| {Path(spec).name} | {args.approach or 'default'} | {args.model or 'from session'} | {sm['n']}"
              f"{skipped} | "
              f"{np.mean([r['t_s'] for r in runs if 't_s' in r]):.1f} | {tt['rms']:.3f} | {tt['sd']:.3f} | {tt['ratio']:.2f} | "
              f"{100 * tt['inside']:.0f} % | {st['rms']:.3f} | {st['sd']:.3f} | {st['ratio']:.2f} | "
              f"{100 * st['inside']:.0f} % | {sm['chi2dof']:.2f} | {rr} |", flush=True)
        print(f"  ({time.perf_counter() - t0:.0f} s wall)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
