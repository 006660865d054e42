"""Identification benchmark: solve time against scipy, and accuracy against the Cramér-Rao bound.

Table 1: time of one Ipopt solve of the identification NLP (built once, then timed; median of a
few repeats) for n = 16 … 10,000 samples, next to ``scipy.optimize.least_squares`` minimising the
*same* whitened residual with the same exact sparse Jacobian (CasADi-generated), from the same
start, in the same run. Table 2: Monte-Carlo RMS axis error of the ML and the paper's estimator
against the Cramér-Rao bound (ML residual Jacobian at the truth, σ = encoder step/√12) for the
paper's pattern and ±20° grids.

Table 0: the whole ``identify`` command (start, read, fit, write) at 16 … 1,000,000 rows as a subprocess:
wall, CPU and peak RSS, against a Python that numpy-loadtxt-s the same file, in the same run.

Table R (``--run-log``): a therapy run's log (the default protocol on the twin, about 21,000 rows)
identified alone and with the patient's stop-and-go session (``identification.combined``), and the
same rows as a continuous session alone through the sweep's estimator (``identification.continuous``,
the route a run log took before), each the whole command as a subprocess, beside the numpy peer.

Run: ``.venv/bin/python benchmarks/identify.py [--quick] [--whole-only] [--whole 16,1000,...]``.
"""
from __future__ import annotations

import sys
from pathlib import Path

# this folder holds benchmarks/hil.py: keep it from shadowing the hil package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import argparse  # noqa: E402
import json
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
from ankle_ocp.formats.session import Session, write_session
from ankle_ocp.simulate import simulate_session
from identification import information as info
from identification.fit import rig_frame_angles, _solve_once, _x0, identify
from identification.nlp import NlpLayout, bounds, build_solver, pack_parameters, sample_data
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
    ax0 = rig_frame_angles((0.0, 70.0, 30.0, 5.0), "right")  # an off-nominal start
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
    D = sample_data(p, n)[:18]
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


def _session_file(n: int, workdir: Path) -> tuple[Path, np.ndarray]:
    """An n-row session CSV (uniform ±20° poses, the paper's encoders) and its readings (deg). A
    large session repeats up to ten 10,000-pose acquisitions with fresh noise (the simulator's
    closed chain per pose is not identify's cost)."""
    rng = np.random.default_rng(n)
    pattern = parse_pattern("paper") if n == 16 else random_poses(min(n, 10000), 20.0, rng)
    parts = [simulate_session(TRUTH, pattern, ENC, seed=1 + k)[0] for k in range(min(-(-n // len(pattern)), 10))]
    reps = -(-n // sum(p.n for p in parts))
    cat = lambda f: np.tile(np.concatenate([getattr(p, f) for p in parts]), reps)[:n]  # noqa: E731
    s = Session(cat("psi_deg"), cat("theta_deg"), cat("phi_deg"), None, None, source="benchmark")
    path = workdir / f"s{n}.csv"
    write_session(s, path)
    return path, np.column_stack([s.psi_deg, s.theta_deg, s.phi_deg])


def _run(cmd: list[str], env: dict) -> tuple[float, float, float]:
    """Wall s, CPU s (user + system) and peak RSS (MB) of a subprocess."""
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)
    return wall, cpu, cpu1.ru_maxrss / 1024


def whole_command(n: int, workdir: Path, with_scipy: bool) -> dict:
    """``ankle-ocp identify`` on an n-row session as a subprocess (wall, CPU, peak RSS: the
    largest so far, ru_maxrss of the children; sizes run in increasing order), and in the same
    run the peer: a Python that imports numpy and ``numpy.loadtxt``-s the same file; optionally
    scipy least squares on the same whitened residual."""
    path, meas = _session_file(n, workdir)
    out = workdir / f"m{n}.json"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}  # a user's bytecode cache
    env["PYTHONPATH"] = str(Path(__file__).resolve().parent.parent)
    wall, cpu, rss = _run([sys.executable, "-m", "ankle_ocp", "identify", str(path), "--out", str(out), "--force"], env)
    peer_wall, peer_cpu, _ = _run([sys.executable, "-c", "import sys, numpy; numpy.loadtxt(sys.argv[1], delimiter=',', "
                                   "skiprows=1, comments='#')", str(path)], env)
    fit = json.loads(out.read_text())["fit"]
    return {"wall": wall, "cpu": cpu, "rss": rss, "solve": fit["solve_time_s"], "peer_wall": peer_wall,
            "peer_cpu": peer_cpu, "scipy": scipy_fit(meas) if with_scipy else None}


def scipy_fit(meas: np.ndarray) -> float:
    """Seconds for scipy least squares (trf, exact sparse Jacobian) on the whitened ML residual of
    all rows, from the off-nominal start, joint angles from the closed chain."""
    n = len(meas)
    sigma = np.radians(ENC.sigma_deg())
    t0 = time.process_time()
    ax0 = rig_frame_angles((0.0, 70.0, 30.0, 5.0), "right")
    x0 = _x0(ax0, meas, None)
    lay = NlpLayout(n, False)
    p = pack_parameters(np.radians(meas), sigma, None, 0.05, 75.0, "ml")
    D = sample_data(p, n)[:18]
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


def run_log_rows(workdir: Path) -> list[tuple[str, list[str], Path]]:
    """The twin's session and run-log files for Table R: (row name, identify arguments, file to loadtxt)."""
    from ankle_ocp.formats.runlog import read_run_log, run_log_session
    from ankle_ocp.limits import RigLimits
    from hil.acquire import acquire
    from hil.executor import run_plan
    from hil.sim_rig import SimRig
    from trajectories.planner import plan_protocol
    from trajectories.protocol import Protocol

    axes = (TRUTH.theta_z_deg, TRUTH.theta_y_deg, TRUTH.phi_z_deg, TRUTH.phi_y_deg)
    session = workdir / "session.csv"
    s = acquire(SimRig(sim_axes=axes, realtime=False), parse_pattern("grid:12:5"), session, echo=None)
    model = identify(s, EncoderModel.for_session(s.comments)).model
    log = workdir / "run_log.csv"
    run_plan(SimRig(sim_axes=axes, realtime=False), plan_protocol(model, Protocol.load()), RigLimits(), log,
             model=model, echo=None)
    cont = workdir / "run_as_continuous_session.csv"
    write_session(run_log_session(read_run_log(log)), cont)
    return [("run log alone", [str(log)], log, "3, 4, 5"), ("session + run log", [str(session), str(log)], log, "3, 4, 5"),
            ("the run's rows as a continuous session (sweep estimator)", [str(cont)], cont, "0, 1, 2")]


def run_log_table(workdir: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parent.parent)
    rows = run_log_rows(workdir)
    n = sum(1 for ln in rows[0][2].read_text().splitlines() if ln and not ln.startswith("#")) - 1
    print(f"Table R: a therapy run's log ({n} rows, default protocol on the twin), the whole identify command")
    print("| identify | rows used | wall s | CPU s | fit s | peer (numpy loadtxt of the log) wall / CPU s | CPU / peer |")
    print("|---|---|---|---|---|---|---|")
    for name, args, path, cols in rows:
        out = workdir / "m.json"
        wall, cpu, _ = _run([sys.executable, "-m", "ankle_ocp", "identify", *args, "--out", str(out), "--force"], env)
        lines = path.read_text().splitlines()
        head = next(i for i, ln in enumerate(lines) if not ln.startswith("#")) + 1      # the comments and the header
        pw, pc, _ = _run([sys.executable, "-c", "import sys, numpy; numpy.loadtxt(sys.argv[1], delimiter=',', "
                          f"skiprows={head}, comments='#', usecols=({cols}))", str(path)], env)
        fit = json.loads(out.read_text())["fit"]
        print(f"| {name} | {fit['n_samples']} | {wall:.2f} | {cpu:.2f} | {fit['solve_time_s']:.2f} | {pw:.2f} / {pc:.2f} "
              f"| {cpu / pc:.1f} |", flush=True)
    print()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run-log", action="store_true", help="only Table R (a therapy run's log)")
    ap.add_argument("--quick", action="store_true", help="fewer sizes and Monte-Carlo seeds")
    ap.add_argument("--whole", default="16,1000,10000,100000,1000000",
                    help="session sizes for the whole-command table (comma-separated; '' to skip)")
    ap.add_argument("--scipy-max", type=int, default=10000, help="largest n of the whole-command table also fitted with scipy")
    ap.add_argument("--whole-only", action="store_true", help="only the whole-command table")
    args = ap.parse_args()
    if args.run_log:
        with tempfile.TemporaryDirectory() as tmp:
            run_log_table(Path(tmp))
        return
    if args.whole:
        print("Table 0: whole command (read, check, fit, covariance, write) against a peer in the same run: python + numpy")
        print("loadtxt of the same file; CPU = user + system of the process; scipy: least squares fit alone (CPU s)")
        print(f"{'n':>8} {'wall s':>7} {'CPU s':>6} {'peak MB':>8} {'fit s':>6} {'peer wall s':>11} {'peer CPU s':>10} "
              f"{'wall/peer':>9} {'CPU/peer':>8} {'scipy CPU s':>11}")
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPATH"] = str(Path(__file__).resolve().parent.parent)
        _run([sys.executable, "-m", "ankle_ocp", "--help"], env)          # bytecode cache warm, as on a user's machine
        with tempfile.TemporaryDirectory() as tmp:
            for n in sorted(int(v) for v in args.whole.split(",") if v):
                r = whole_command(n, Path(tmp), n <= args.scipy_max)
                sc = f"{r['scipy']:>11.2f}" if r["scipy"] is not None else f"{'-':>11}"
                print(f"{n:>8} {r['wall']:>7.2f} {r['cpu']:>6.2f} {r['rss']:>8.0f} {r['solve']:>6.2f} {r['peer_wall']:>11.2f} "
                      f"{r['peer_cpu']:>10.2f} {r['wall'] / r['peer_wall']:>9.2f} {r['cpu'] / r['peer_cpu']:>8.2f} {sc}",
                      flush=True)
        print()
        if args.whole_only:
            return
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
