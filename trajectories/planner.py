"""Plan a therapy protocol: exercises → rest-to-rest strokes → time-optimal jerk-limited samples.

``plan_protocol(model, protocol, limits) -> Plan``. Each exercise is broken into *strokes*, i.e.
motions between two rest points along a path in clinical coordinates (see :mod:`.paths`):

* ``dfpf``: neutral → first end (df if > 0, else pf), hold; each repetition: → other end, hold,
  → first end, hold; finally → neutral. β stays 0, so the foot turns about the TTJ axis only.
* ``inev``: the same with inv/ev and α = 0 (STJ axis only).
* ``circumduction``: neutral → (df, 0), hold; each repetition is one smooth loop through the
  DF, INV, PF, EV end points (one stroke, or four arcs with a hold at each end when hold_s > 0);
  then → neutral.

Every stroke slows toward the ends of the protocol's ROM (:class:`ankle_ocp.rom.EndRange`: a wrong
zero or model then meets the foot slowly, safety H56). A stroke's time law comes from the OCP
(:mod:`.ocp`) warm-started with toppra (:mod:`.bounds`), solved once per distinct stroke (the
end-range speed is not time-symmetric, so a stroke and its reverse are solved apart); with ``period_s`` the repetitions come from the
minimum-jerk QP of :mod:`.paced`. Every stroke is resampled at the control rate (duration rounded
up to whole periods by a slight time stretch) and checked by finite differences; a stroke that
would overshoot a limit between OCP nodes is re-solved with limits tightened by the overshoot.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp import checks
from ankle_ocp.errors import BadInput, SolverFailure
from ankle_ocp.formats.plan import Plan, samples_hash
from ankle_ocp.limits import GIMBALS, RigLimits
from ankle_ocp.model import PatientModel, model_hash
from ankle_ocp.rom import END_RANGE, EndRange, Rom
from trajectories.bounds import toppra_profile
from trajectories.ocp import DEFAULT_N, solve_stroke
from trajectories.paced import RepSpec, minimum_period, solve_rep
from trajectories.paths import GimbalMap, LinePath, LoopPath, Path, fit_path
from trajectories.protocol import Exercise, Protocol

PAD_S = 0.1              #: stillness at neutral at the very start and end of a plan
MARGIN = 0.002           #: limits are tightened by this fraction in the OCP
THETA_CLEARANCE_DEG = 80.0  #: |θ| kept below this (gimbal lock at ±90°)
GIMBAL_NAMES = ("outer gimbal ψ", "inner gimbal θ")


@dataclass
class Stroke:
    """A sampled rest-to-rest stroke: samples at the control rate including both end points."""

    path: Path
    joint: np.ndarray    #: (n+1, 2) α, β degrees
    gimbal: np.ndarray   #: (n+1, 3) ψ, θ, φ degrees
    duration: float      #: n·dt
    toppra_s: float      #: acceleration-limited bound
    ocp_s: float         #: OCP optimum before rounding to whole periods
    solves: int = 1

    def reversed(self) -> "Stroke":
        return Stroke(self.path.reversed(), self.joint[::-1].copy(), self.gimbal[::-1].copy(), self.duration,
                      self.toppra_s, self.ocp_s, 0)


class _Builder:
    """Concatenates chunks of samples: the plan begins with one sample at rest at neutral."""

    def __init__(self, gmap: GimbalMap):
        self.joint = [np.zeros((1, 2))]
        self.gimbal = [gmap.gimbal(np.zeros((1, 2)))]
        self.labels = ["rest"]

    @property
    def n(self) -> int:
        return len(self.labels)

    def stroke(self, st: Stroke, label: str) -> None:
        self.joint.append(st.joint[1:])
        self.gimbal.append(st.gimbal[1:])
        self.labels.extend([label] * (len(st.joint) - 1))

    def hold(self, n: int, label: str) -> None:
        if n <= 0:
            return
        self.joint.append(np.repeat(self.joint[-1][-1:], n, axis=0))
        self.gimbal.append(np.repeat(self.gimbal[-1][-1:], n, axis=0))
        self.labels.extend([label] * n)

    def samples(self, joint: np.ndarray, gimbal: np.ndarray, label: str) -> None:
        self.joint.append(joint[1:])
        self.gimbal.append(gimbal[1:])
        self.labels.extend([label] * (len(joint) - 1))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate(self.joint), np.concatenate(self.gimbal)


class Planner:
    """Plans strokes for one model and rig, caching solved strokes (and their reverses)."""

    def __init__(self, model: PatientModel, limits: RigLimits, *, N: int = DEFAULT_N, rom: Rom | None = None,
                 end_range: EndRange | None = END_RANGE):
        self.model = model
        self.limits = limits
        self.gmap = GimbalMap(model)
        #: every stroke slows toward the ends of the ROM (safety H56)
        self.end_range = None if rom is None or end_range is None else (end_range, rom.joint_limits_deg(model))
        self.N = N
        self._cache: dict[tuple, Stroke] = {}
        self.ocp_solves = 0

    # --- reachability ---------------------------------------------------------------------
    def check_reach(self, paths: list[Path], ex: Exercise) -> None:
        lo, hi = self.limits.lower_deg, self.limits.upper_deg
        worst = (0.0, None)
        for p in paths:
            _, g = self.gmap.sample(p, np.linspace(0, 1, 201))
            for i in range(2):
                over = max(float(np.max(g[:, i]) - hi[i]), float(lo[i] - np.min(g[:, i])), 0.0)
                if over > worst[0]:
                    need = float(np.max(g[:, i])) if np.max(g[:, i]) - hi[i] >= lo[i] - np.min(g[:, i]) else float(np.min(g[:, i]))
                    worst = (over, (i, need))
            th = float(np.max(np.abs(g[:, 1])))
            if th > THETA_CLEARANCE_DEG:
                raise SolverFailure(f"{ex.field} ({ex.kind}): needs the inner gimbal at θ = {th:.1f}°, within "
                                    f"{90 - th:.1f}° of gimbal lock (keep |θ| ≤ {THETA_CLEARANCE_DEG:g}°)")
        if worst[1] is not None:
            i, need = worst[1]
            raise SolverFailure(
                f"{ex.field} ({ex.kind}): the rig cannot reach it: the {GIMBAL_NAMES[i]} would need {need:.2f}°, "
                f"beyond its range [{lo[i]:g}, {hi[i]:g}]° by {worst[0]:.2f}° (reduce the end points or check the model axes)")

    # --- strokes --------------------------------------------------------------------------
    def stroke(self, path: Path, cap: float, what: str) -> Stroke:
        key, rkey = (path, cap), (path.reversed(), cap)
        if key in self._cache:
            st = self._cache[key]
            return Stroke(st.path, st.joint, st.gimbal, st.duration, st.toppra_s, st.ocp_s, 0)
        if rkey in self._cache and self.end_range is None:   # the end-range speed is not time-symmetric
            return self._cache[rkey].reversed()
        st = self._solve(path, cap, what)
        self._cache[key] = st
        return st

    def _solve(self, path: Path, cap: float, what: str) -> Stroke:
        L, dt = self.limits, self.limits.dt
        fit = fit_path(self.gmap, path)
        prof = toppra_profile(fit, L, cap, end_range=self.end_range)
        scale = 1.0 - MARGIN
        guess = prof
        solves = 0
        for attempt in range(6):
            sol = solve_stroke(fit, L, cap, guess, N=self.N, scale=scale, what=what, end_range=self.end_range)
            solves += 1
            n = max(1, math.ceil(sol.T / dt - 1e-9))
            s = sol.at_times(np.arange(n + 1) * dt, n * dt)
            s[0], s[-1] = 0.0, 1.0
            joint, gim = self.gmap.sample(path, s)
            pk = checks.peaks(gim, L, dt, joint, cap, end_range=self.end_range)
            if pk.worst <= 1.0 - 1e-6:
                break
            scale *= (1.0 - MARGIN) / pk.worst
            guess = sol
        else:
            raise SolverFailure(f"{what}: the resampled stroke still exceeds the limits by "
                                f"{100 * (pk.worst - 1):.2f} % after {solves} OCP solves")
        self.ocp_solves += solves
        return Stroke(path, joint, gim, n * dt, prof.duration, sol.T, solves)

    # --- exercises ------------------------------------------------------------------------
    def exercise(self, ex: Exercise, b: _Builder) -> dict:
        lab = ex.label
        dt = self.limits.dt
        n_hold = int(round(ex.hold_s / dt))
        cap = ex.max_speed_dps
        if ex.kind == "dfpf":
            e1, e2 = ((ex.df_deg, 0.0), (-ex.pf_deg, 0.0)) if ex.df_deg > 0 else ((-ex.pf_deg, 0.0), (ex.df_deg, 0.0))
        elif ex.kind == "inev":
            e1, e2 = ((0.0, ex.inv_deg), (0.0, -ex.ev_deg)) if ex.inv_deg > 0 else ((0.0, -ex.ev_deg), (0.0, ex.inv_deg))
        else:
            e1 = e2 = (ex.df_deg, 0.0)
        neutral = (0.0, 0.0)
        approach = LinePath(neutral, e1)
        if ex.kind == "circumduction":
            loop = LoopPath(ex.df_deg, ex.pf_deg, ex.inv_deg, ex.ev_deg)
            if ex.hold_s > 0:
                q = math.pi / 2
                rep_paths: list[Path] = [LoopPath(ex.df_deg, ex.pf_deg, ex.inv_deg, ex.ev_deg, i * q, (i + 1) * q) for i in range(4)]
            else:
                rep_paths = [loop]
        else:
            rep_paths = [LinePath(e1, e2), LinePath(e2, e1)]
        self.check_reach([approach] + rep_paths, ex)

        start_n = b.n
        bound = 0.0
        solves_before = self.ocp_solves
        # approach + first hold
        if approach.length_deg > 0:
            st = self.stroke(approach, cap, f"{ex.field} ({ex.kind}) move from neutral")
            b.stroke(st, f"{lab}:move")
            bound += st.toppra_s
        b.hold(n_hold, f"{lab}:move")
        bound += n_hold * dt
        mode = "time-optimal"
        if ex.period_s is None:
            strokes = [self.stroke(p, cap, f"{ex.field} ({ex.kind}) repetition") for p in rep_paths]
            for r in range(1, ex.reps + 1):
                for st in strokes:
                    b.stroke(st, f"{lab}:rep{r}")
                    b.hold(n_hold, f"{lab}:rep{r}")
            bound += ex.reps * sum(st.toppra_s + n_hold * dt for st in strokes)
        else:
            mode = "paced"
            joint, gim, rep_bound = self._paced(ex, e1, e2, n_hold, cap)
            for r in range(1, ex.reps + 1):
                b.samples(joint, gim, f"{lab}:rep{r}")
            bound += ex.reps * rep_bound
        if approach.length_deg > 0:
            st = self.stroke(approach.reversed(), cap, f"{ex.field} ({ex.kind}) move to neutral")
            b.stroke(st, f"{lab}:move")
            bound += st.toppra_s
        n_samples = b.n - start_n
        return {"label": lab, "kind": ex.kind, "mode": mode, "reps": ex.reps,
                "start_index": start_n, "n_samples": n_samples, "duration_s": round(n_samples * dt, 4),
                "toppra_bound_s": round(bound, 4), "ocp_solves": self.ocp_solves - solves_before}

    def _paced(self, ex: Exercise, e1, e2, n_hold: int, cap: float) -> tuple[np.ndarray, np.ndarray, float]:
        dt, L = self.limits.dt, self.limits
        if ex.kind == "circumduction":
            path: Path = LoopPath(ex.df_deg, ex.pf_deg, ex.inv_deg, ex.ev_deg)
            waypoints = (0.25, 0.5, 0.75, 1.0) if ex.hold_s > 0 else (1.0,)
        else:
            path = LinePath(e1, e2)
            waypoints = (1.0, 0.0)
        fit = fit_path(self.gmap, path)
        slope = float(np.max(np.abs(fit.eval(np.linspace(0, 1, 401), order=1)[:, 2:])))
        spec = RepSpec(waypoints, ex.hold_s, cap * dt / slope * (1 - MARGIN))
        rep_bound = len(waypoints) * n_hold * dt + sum(
            self.stroke(p, cap, f"{ex.field} bound").toppra_s for p in
            ([LinePath(e1, e2), LinePath(e2, e1)] if ex.kind != "circumduction" else
             ([LoopPath(ex.df_deg, ex.pf_deg, ex.inv_deg, ex.ev_deg, i * math.pi / 2, (i + 1) * math.pi / 2) for i in range(4)]
              if ex.hold_s > 0 else [path])))

        def attempt(period: float):
            x = solve_rep(spec, period, dt)
            if x is None:
                return None
            joint, gim = self.gmap.sample(path, x)
            if checks.peaks(gim, L, dt, joint, cap, end_range=self.end_range).worst > 1.0:
                return None
            return joint, gim

        res = attempt(ex.period_s)
        if res is None:
            best = minimum_period(lambda p: attempt(p) is not None, ex.period_s, dt)
            hint = f"minimum feasible ≈ {best:g} s" if math.isfinite(best) else "no feasible period found"
            raise BadInput(f"{ex.period_s:g} s is too short for {ex.label} with these rig and speed limits ({hint})",
                           file=self._protocol_source, where=f"{ex.field}.period_s")
        return res[0], res[1], rep_bound

    _protocol_source = "protocol"


@casadi_serial
def plan_protocol(model: PatientModel, protocol: Protocol, limits: RigLimits | None = None, *,
                  N: int = DEFAULT_N, end_range: EndRange | None = END_RANGE) -> Plan:
    """Plan every exercise of ``protocol`` for ``model`` on a rig with ``limits`` (defaults if None),
    slowing toward the ends of the protocol's ROM by ``end_range`` (None: not, for comparisons)."""
    limits = limits or RigLimits()
    t0 = time.perf_counter()
    planner = Planner(model, limits, N=N, rom=protocol.rom, end_range=end_range)
    planner._protocol_source = protocol.source
    b = _Builder(planner.gmap)
    n_rest = int(round(protocol.rest_s / limits.dt))
    n_pad = int(round(PAD_S / limits.dt))
    b.hold(n_pad, "rest")
    exercises = []
    for i, ex in enumerate(protocol.exercises):
        if i > 0:
            b.hold(n_rest, "rest")
        exercises.append(planner.exercise(ex, b))
    b.hold(n_pad, "rest")
    joint, gim = b.arrays()
    t = np.arange(len(joint)) * limits.dt
    plan = Plan(t, gim, joint, b.labels, limits.dt, limits=limits)
    plan.summary = summarize(plan, planner, protocol, exercises, time.perf_counter() - t0)
    return plan


def plan_exercise(model: PatientModel, exercise: Exercise, limits: RigLimits | None = None, rest_s: float = 0.0) -> Plan:
    """Plan a single exercise (a convenience for scripts and tests)."""
    rom = Rom(max(exercise.df_deg, 1), max(exercise.pf_deg, 1), max(exercise.inv_deg, 1), max(exercise.ev_deg, 1))
    return plan_protocol(model, Protocol(rest_s, rom, (exercise,), "exercise"), limits)


def summarize(plan: Plan, planner: Planner, protocol: Protocol, exercises: list[dict], plan_time_s: float) -> dict:
    L = planner.limits
    dt = L.dt
    caps = {e.label: e.max_speed_dps for e in protocol.exercises}
    by_label = {e.label: e for e in protocol.exercises}
    warnings: list[str] = []
    out_ex = []
    for e in exercises:
        sl = slice(max(e["start_index"] - 1, 0), e["start_index"] + e["n_samples"])
        pk = checks.peaks(plan.gimbal[sl], L, dt, plan.joint[sl], caps[e["label"]], end_range=planner.end_range)
        d = {k: v for k, v in e.items() if k not in ("start_index", "n_samples")}
        d["ratio_to_toppra"] = round(e["duration_s"] / e["toppra_bound_s"], 4) if e["toppra_bound_s"] > 0 else None
        d["peak_fraction"] = pk.to_dict()
        clin = planner.gmap.clinical_of_joint(plan.joint[sl])
        d["clinical_range_deg"] = {"df": round(float(max(clin[:, 0].max(), 0)), 3), "pf": round(float(max(-clin[:, 0].min(), 0)) + 0.0, 3),
                                   "inv": round(float(max(clin[:, 1].max(), 0)), 3), "ev": round(float(max(-clin[:, 1].min(), 0)) + 0.0, 3)}
        ex = by_label[e["label"]]
        for key in ("df", "pf", "inv", "ev"):
            asked = float(getattr(ex, f"{key}_deg"))
            got = d["clinical_range_deg"][key]
            if asked > 0 and got < asked - 0.5:  # never beyond: the loop shape can fall short
                warnings.append(f"{e['label']}: reaches {key.upper()} {got:.1f} deg of the {asked:g} deg asked "
                                f"(end points too lopsided for one smooth loop; split it into dfpf and inev)")
        out_ex.append(d)
    pk = checks.peaks(plan.gimbal, L, dt)
    total_bound = (sum(e["toppra_bound_s"] for e in exercises) + protocol.rest_s * max(len(exercises) - 1, 0)
                   + 2 * int(round(PAD_S / dt)) * dt)
    return {
        "duration_s": round(plan.duration, 4),
        "toppra_bound_s": round(total_bound, 4),
        "ratio_to_toppra": round(plan.duration / total_bound, 4) if total_bound > 0 else None,
        "n_samples": len(plan.t),
        "control_rate_hz": L.control_rate_hz,
        "peak_fraction": pk.to_dict(),
        "limits": L.to_dict(),
        "model_hash": model_hash(planner.model),
        "side": planner.model.side,
        "rom_deg": {"df": protocol.rom.df, "pf": protocol.rom.pf, "inv": protocol.rom.inv, "ev": protocol.rom.ev},
        "plan_samples_hash": samples_hash(plan),
        "gimbals": list(GIMBALS),
        "plan_time_s": round(plan_time_s, 3),
        "ocp_solves": planner.ocp_solves,
        "protocol": protocol.source,
        "exercises": out_ex,
        "warnings": warnings,
    }
