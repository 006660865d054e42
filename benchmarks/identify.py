"""Identification benchmark: solve time against scipy, and accuracy against the Cramér-Rao bound.

Table 1: time of one Ipopt solve of the identification NLP (built once, then timed; median of a
few repeats) for n = 16 … 10,000 samples, next to ``scipy.optimize.least_squares`` minimising the
*same* whitened residual with the same exact sparse Jacobian (CasADi-generated), from the same
start, in the same run. Table 2: Monte-Carlo RMS axis error of the ML and the paper's estimator
against the Cramér-Rao bound (ML residual Jacobian at the truth, σ = encoder step/√12) for the
paper's pattern and ±20° grids.

Run: ``.venv/bin/python benchmarks/identify.py [--quick]``.
"""
from __future__ import annotations

import sys
from pathlib import Path

# this folder holds benchmarks/hil.py: keep it from shadowing the hil package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import argparse  # noqa: E402
import os
import resource
import statistics
import subprocess
import tempfile
import time

import numpy as np
import scipy.optimize
import scipy.sparse

from ankle_ocp.model import PatientModel, axis_angle_between_deg
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.formats.pattern import grid_pattern, parse_pattern
from ankle_ocp.formats.session import write_session
from ankle_ocp.simulate import simulate_session
from identification import information as info
from identification.fit import _rig_frame_angles, _solve_once, _x0, identify
from identification.nlp import NlpLayout, bounds, build_solver, pack_parameters
from identification.residuals import sample_residual_jacobians

TRUTH = PatientModel(10.0, 79.0, 42.0, 22.0)
ENC = EncoderModel.paper()


def random_poses(n: int, amp: float, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-amp, amp, (n, 2))


def time_solvers(n: int, repeats: int) -> tuple[float, float, float, float, float]:
    rng = np.random.default_rng(n)
    pattern = parse_pattern("paper") if n == 16 else random_poses(n, 20.0, rng)
    s, _ = simulate_session(TRUTH, pattern, ENC, seed=1)
    meas = np.column_stack([s.psi_deg, s.theta_deg, s.phi_deg])
    sigma = np.radians(ENC.sigma_deg())
    ax0 = _rig_frame_angles((0.0, 70.0, 30.0, 5.0), "right")  # an off-nominal start
    x0 = _x0(ax0, meas, None)
    t_build = time.perf_counter()
    build_solver(n, False, "ml", True)
    t_build = time.perf_counter() - t_build
    ipopt_times, x_ip = [], None
    for _ in range(repeats):
        x_ip, f_ip, status, dt = _solve_once(meas, None, sigma, 0.05, 75.0, "ml", x0)
        ipopt_times.append(dt)
    lay = NlpLayout(n, False)
    p = pack_parameters(np.radians(meas), sigma, None, 0.05, 75.0, "ml")
    D = np.asarray(p[6 * n + 5:]).reshape(n, 21).T[:18]
    F = sample_residual_jacobians("ml", False).map(n, "serial")
    lbx, ubx = bounds(lay)
    # sparsity of the block-arrow Jacobian: rows 3i..3i+2 depend on the 4 axes and on q_i
    rows = np.repeat(np.arange(3 * n), 6)
    cols = np.concatenate([np.r_[0:4, 4 + 2 * i, 5 + 2 * i] for i in range(n) for _ in range(3)])
    sparse = n > 500

    def _eval(x):
        r, Js, Jq = F(x[:4], x[4:].reshape(n, 2).T, D, 1.0)
        return np.asarray(r).T.ravel(), np.asarray(Js).reshape(3, n, 4).transpose(1, 0, 2), np.asarray(Jq).reshape(3, n, 2).transpose(1, 0, 2)

    def fun(x):
        return _eval(x)[0]

    def jac(x):
        _, Js, Jq = _eval(x)
        vals = np.concatenate([Js, Jq], axis=2).reshape(-1)
        J = scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(3 * n, lay.n_x))
        return J if sparse else J.toarray()

    sp_times, f_sp = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = scipy.optimize.least_squares(fun, x0, jac=jac, bounds=(lbx, ubx), method="trf", tr_solver="lsmr" if sparse else "exact",
                                         x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-10, max_nfev=500)
        sp_times.append(time.perf_counter() - t0)
        f_sp = 0.5 * float(r.fun @ r.fun)
    f_ipopt = 0.5 * float(fun(x_ip) @ fun(x_ip))
    return t_build, statistics.median(ipopt_times), statistics.median(sp_times), f_ipopt, f_sp


def crb_sd(pattern: np.ndarray) -> tuple[float, float]:
    s, gt = simulate_session(TRUTH, pattern, EncoderModel.exact())
    n = s.n
    lay = NlpLayout(n, False)
    x = np.concatenate([np.radians([10.0, 79.0, 42.0, 22.0]), np.radians(np.column_stack([gt["alpha_deg"], gt["beta_deg"]])).ravel()])
    meas = np.radians(np.column_stack([s.psi_deg, s.theta_deg, s.phi_deg]))
    sigma = np.radians(ENC.sigma_deg())
    p = pack_parameters(meas, sigma, None, 0.05, 75.0, "ml")
    cv = info.covariance(x, p, lay, "ml", meas, sigma, scale_by_residual=False)
    C = cv["cov"][:4, :4]
    return (info.axis_uncertainty((x[0], x[1]), C[:2, :2]).sd_deg, info.axis_uncertainty((x[2], x[3]), C[2:, 2:]).sd_deg)


def monte_carlo(pattern: np.ndarray, estimator: str, seeds: int) -> tuple[float, float]:
    et, es = [], []
    for seed in range(seeds):
        s, _ = simulate_session(TRUTH, pattern, ENC, seed=1000 + seed)
        m = identify(s, ENC, estimator=estimator).model
        et.append(axis_angle_between_deg(m.ttj_axis(), TRUTH.ttj_axis()))
        es.append(axis_angle_between_deg(m.stj_axis(), TRUTH.stj_axis()))
    return float(np.sqrt(np.mean(np.square(et)))), float(np.sqrt(np.mean(np.square(es))))


def whole_command(n: int, workdir: Path) -> tuple[float, float, float, float]:
    """``ankle-ocp identify`` on an n-row session (uniform ±20° poses) as a subprocess: wall time,
    peak RSS (MB) and the fit's solve time; then scipy least squares on the same whitened residual
    from the same off-nominal start, in the same run (the peer the ratio is taken against)."""
    rng = np.random.default_rng(n)
    pattern = parse_pattern("paper") if n == 16 else random_poses(n, 20.0, rng)
    # a large session is simulated as 10,000 distinct poses repeated with fresh noise (the closed
    # chain per pose is the simulator's, not identify's, cost)
    base = pattern if n <= 10000 else pattern[:10000]
    parts, k = [], 0
    while sum(len(p.psi_deg) for p in parts) < n:
        parts.append(simulate_session(TRUTH, base, ENC, seed=1 + k)[0])
        k += 1
    cat = lambda a: np.concatenate(a)[:n]  # noqa: E731
    from ankle_ocp.formats.session import Session  # local import: benchmark helper
    s = Session(cat([p.psi_deg for p in parts]), cat([p.theta_deg for p in parts]), cat([p.phi_deg for p in parts]),
                None, None, source="benchmark")
    path, out = workdir / f"s{n}.csv", workdir / f"m{n}.json"
    write_session(s, path)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ankle_ocp", "identify", str(path), "--out", str(out), "--force"],
                   check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)
    rss_mb = cpu1.ru_maxrss / 1024
    import json  # local import: benchmark helper
    solve = json.loads(out.read_text())["fit"]["solve_time_s"]
    meas = np.column_stack([s.psi_deg, s.theta_deg, s.phi_deg])
    t_sp = scipy_fit(meas)
    return wall, cpu, rss_mb, solve, t_sp


def scipy_fit(meas: np.ndarray) -> float:
    """Seconds for scipy least squares (trf, exact sparse Jacobian) on the whitened ML residual of
    all rows, from the off-nominal start, joint angles from the closed chain."""
    n = len(meas)
    sigma = np.radians(ENC.sigma_deg())
    t0 = time.process_time()
    ax0 = _rig_frame_angles((0.0, 70.0, 30.0, 5.0), "right")
    x0 = _x0(ax0, meas, None)
    lay = NlpLayout(n, False)
    p = pack_parameters(np.radians(meas), sigma, None, 0.05, 75.0, "ml")
    D = np.asarray(p[6 * n + 5:]).reshape(n, 21).T[:18]
    F = sample_residual_jacobians("ml", False).map(n, "serial")
    lbx, ubx = bounds(lay)
    rows = np.repeat(np.arange(3 * n), 6)
    cols = (np.column_stack([np.tile(np.arange(4), (n, 1)), 4 + 2 * np.arange(n), 5 + 2 * np.arange(n)])[:, None, :]
            .repeat(3, axis=1).reshape(-1))

    def fun(x):
        return np.asarray(F(x[:4], x[4:].reshape(n, 2).T, D, 1.0)[0]).T.ravel()

    def jac(x):
        _, Js, Jq = F(x[:4], x[4:].reshape(n, 2).T, D, 1.0)
        vals = np.concatenate([np.asarray(Js).reshape(3, n, 4).transpose(1, 0, 2),
                               np.asarray(Jq).reshape(3, n, 2).transpose(1, 0, 2)], axis=2).reshape(-1)
        return scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(3 * n, lay.n_x))

    scipy.optimize.least_squares(fun, x0, jac=jac, bounds=(lbx, ubx), method="trf", tr_solver="lsmr", x_scale="jac",
                                 xtol=1e-12, ftol=1e-12, gtol=1e-10, max_nfev=500)
    return time.process_time() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer sizes and Monte-Carlo seeds")
    ap.add_argument("--whole", default="16,1000,10000,100000",
                    help="session sizes for the whole-command table (comma-separated; '' to skip)")
    args = ap.parse_args()
    if args.whole:
        print("Table 0: whole command (read, check, fit, covariance, write) against scipy's fit alone, same run")
        print("(CPU seconds: the machine is shared, wall time is not the program's; the command's CPU includes Python's start)")
        print(f"{'n':>8} {'wall s':>8} {'command CPU s':>13} {'solve s':>8} {'peak MB':>8} {'scipy fit CPU s':>15} {'command/scipy':>13}")
        with tempfile.TemporaryDirectory() as tmp:
            for n in [int(v) for v in args.whole.split(",") if v]:
                wall, cpu, rss, solve, t_sp = whole_command(n, Path(tmp))
                print(f"{n:>8} {wall:>8.2f} {cpu:>13.2f} {solve:>8.2f} {rss:>8.0f} {t_sp:>15.2f} {cpu / t_sp:>13.2f}", flush=True)
        print()
    sizes = [16, 100, 1000] if args.quick else [16, 100, 1000, 10000]
    print("Table 1: one solve of the identification NLP (built once), median of repeats")
    print(f"{'n':>7} {'build s':>8} {'ipopt s':>9} {'scipy s':>9} {'scipy/ipopt':>11} {'ipopt s/sample':>15} {'obj ipopt':>10} {'obj scipy':>10}")
    per_sample = []
    for n in sizes:
        reps = 5 if n <= 1000 else 2
        tb, ti, ts, fi, fs = time_solvers(n, reps)
        per_sample.append(ti / n)
        print(f"{n:>7} {tb:>8.3f} {ti:>9.4f} {ts:>9.4f} {ts / ti:>11.1f} {ti / n * 1e6:>12.1f} us {fi:>10.2f} {fs:>10.2f}")
    print(f"cost per sample, largest/smallest n ratio (n >= 100): {per_sample[-1] / per_sample[1]:.2f} (1.0 = linear)")
    print()
    seeds = 20 if args.quick else 100
    print(f"Table 2: RMS axis error (deg) over {seeds} seeds, paper's encoders, vs Cramér-Rao bound")
    print(f"{'pattern':>12} {'n':>4} {'CRB TTJ':>8} {'CRB STJ':>8} {'ML TTJ':>7} {'ML STJ':>7} {'ML/CRB':>7} {'paper TTJ':>9} {'paper STJ':>9} {'paper/CRB':>9}")
    for name, pat in (("paper", parse_pattern("paper")), ("+-20 7x7", grid_pattern(20, 7)), ("+-20 10x10", grid_pattern(20, 10))):
        ct, cs = crb_sd(pat)
        mt, ms = monte_carlo(pat, "ml", seeds)
        pt, ps = monte_carlo(pat, "paper", seeds)
        print(f"{name:>12} {len(pat):>4} {ct:>8.3f} {cs:>8.3f} {mt:>7.3f} {ms:>7.3f} {max(mt / ct, ms / cs):>7.2f} {pt:>9.3f} {ps:>9.3f} {max(pt / ct, ps / cs):>9.2f}")


if __name__ == "__main__":
    main()
