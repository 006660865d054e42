"""Benchmark of `ankle-ocp plan` (run: .venv/bin/python benchmarks/plan.py).

Cases: a 10-rep dfpf, a 10-rep inev and the default 3-exercise protocol, for the textbook model
(10, 79, 42, 22): planning time (cold = including the one-off Ipopt solver build, warm = solver
cached), plan duration, ratio to the toppra (acceleration-limited) bound, finite-difference limit
violations, and the off-axis error of a naive plan (ruckig point-to-point between the gimbal end
poses, the foot following through the closed chain) next to ours. Plus the exact case: a
rest-to-rest stroke whose gimbal path is a straight line (TTJ along Z, so dfpf moves ψ only),
where ruckig's time-optimal jerk-limited duration is the exact answer for the OCP.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ankle_ocp.model import PatientModel  # noqa: E402
from ankle_ocp.chain import ChainData, ChainModel, solve_chain  # noqa: E402
from trajectories import ocp, paths  # noqa: E402
from ankle_ocp.checks import finite_differences  # noqa: E402
from ankle_ocp.limits import RigLimits  # noqa: E402
from ankle_ocp.moves import GimbalState, move_duration, move_to  # noqa: E402
from trajectories.planner import Planner, plan_protocol  # noqa: E402
from ankle_ocp.rom import Rom  # noqa: E402
from trajectories.protocol import Exercise, Protocol
from scipy.spatial.transform import Rotation  # noqa: E402

L = RigLimits()
MODEL = PatientModel(10, 79, 42, 22)
ROM = Rom(20, 50, 35, 15)


def cold() -> None:
    ocp._solver.cache_clear()
    paths._gimbal_function.cache_clear()


def violations(plan) -> int:
    v, a, j = finite_differences(plan.gimbal[:, :2], L.dt)
    return int(np.sum(np.abs(v) > L.vmax) + np.sum(np.abs(a) > L.amax) + np.sum(np.abs(j) > L.jmax))


def off_axis(R: np.ndarray, u: np.ndarray) -> float:
    rv = Rotation.from_matrix(R).as_rotvec()
    perp = rv - np.outer(rv @ u, u)
    return float(np.degrees(np.linalg.norm(perp, axis=1)).max())


def ours_off_axis(plan, prefix: str, u: np.ndarray) -> float:
    rows = np.array([s.startswith(prefix) for s in plan.segment])
    R = Rotation.from_euler("ZXY", plan.gimbal[rows], degrees=True).as_matrix()
    return off_axis(R, u)


def naive_off_axis(ex: Exercise, u: np.ndarray) -> tuple[float, float]:
    """ruckig between the gimbal poses of the two end points; the ankle follows the closed chain."""
    gmap = paths.GimbalMap(MODEL)
    if ex.kind == "dfpf":
        ends = [(ex.df_deg, 0.0), (-ex.pf_deg, 0.0)]
    else:
        ends = [(0.0, ex.inv_deg), (0.0, -ex.ev_deg)]
    g = gmap.gimbal(gmap.joint_of_clinical(np.array(ends)))
    tr = move_to(GimbalState.at_rest(g[0, :2]), GimbalState.at_rest(g[1, :2]), L)
    chain = ChainModel.from_patient(MODEL)
    data = ChainData(*np.radians(gmap.joint_of_clinical(np.array([ends[0]]))[0]))
    Rs = []
    for p, t in tr.pos:
        pose = solve_chain(chain, data, p, t)
        Rs.append(MODEL.foot_rotation(math.radians(pose.alpha_deg), math.radians(pose.beta_deg)))
    return off_axis(np.array(Rs), u), tr.duration


def main() -> None:
    dfpf = Exercise("dfpf", 1, reps=10, max_speed_dps=20, df_deg=15, pf_deg=30)
    inev = Exercise("inev", 1, reps=10, max_speed_dps=15, inv_deg=20, ev_deg=10)
    cases = [("dfpf ×10", Protocol(0.0, ROM, (dfpf,), "dfpf"), dfpf, MODEL.ttj_axis_rig()),
             ("inev ×10", Protocol(0.0, ROM, (inev,), "inev"), inev, MODEL.stj_axis_rig()),
             ("default protocol", Protocol.load(None), None, None)]
    rows = []
    for name, proto, ex, u in cases:
        cold()
        t0 = time.perf_counter()
        plan = plan_protocol(MODEL, proto, L)
        t_cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        plan = plan_protocol(MODEL, proto, L)
        t_warm = time.perf_counter() - t0
        s = plan.summary
        if ex is not None:
            ours = ours_off_axis(plan, ex.label, np.asarray(u))
            naive, _ = naive_off_axis(ex, np.asarray(u))
            oa = f"{ours:.1e} / {naive:.2f}"
        else:
            ours = max(ours_off_axis(plan, "dfpf[", MODEL.ttj_axis_rig()), ours_off_axis(plan, "inev[", MODEL.stj_axis_rig()))
            oa = f"{ours:.1e} / -"
        rows.append((name, f"{t_cold:.2f}", f"{t_warm:.2f}", f"{s['duration_s']:.2f}", f"{s['ratio_to_toppra']:.3f}",
                     str(violations(plan)), oa))
    head = ("case", "plan s (cold)", "plan s (warm)", "duration s", "ratio toppra", "violations", "off-axis ° ours / naive")
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    print(" | ".join(h.ljust(w) for h, w in zip(head, widths)))
    print("-|-".join("-" * w for w in widths))
    for r in rows:
        print(" | ".join(c.ljust(w) for c, w in zip(r, widths)))

    # exact case: TTJ along the outer gimbal's Z axis → dfpf moves ψ only, a straight gimbal line
    print()
    exact_model = PatientModel(0.0, 90.0, 42.0, 22.0)
    planner = Planner(exact_model, L)
    gm = planner.gmap
    print("exact case (TTJ ∥ Z, rest-to-rest, ψ only): OCP vs ruckig time-optimal jerk-limited duration")
    print("stroke | OCP s | ruckig s | OCP/ruckig")
    for end in [(15.0, 0.0), (-30.0, 0.0), (5.0, 0.0)]:
        st = planner.stroke(paths.LinePath((0.0, 0.0), end), 1e4, "exact")
        g = gm.gimbal(gm.joint_of_clinical(np.array([end])))[0, :2]
        ref = move_duration([0.0, 0.0], g, L)
        print(f"0 → {end[0]:+.0f}° (ψ {g[0]:+.1f}°) | {st.ocp_s:.4f} | {ref:.4f} | {st.ocp_s / ref:.4f}")


if __name__ == "__main__":
    main()
