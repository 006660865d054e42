"""The designed session as a loop over stages: after each, the next is designed for the patients the
estimate so far allows, or the session stops, and says why.

The first stage is the population-safe pattern of :func:`identification.design.design` (its rule
over the anatomy prior). Every later stage is designed by
:func:`identification.sequential.redesign_for_prior` for the current estimate, with the population
rule over the patients that estimate allows (:func:`identification.sequential.estimate_safety`):
as the cones narrow, that population narrows and the poses may go further out, so each stage
carries more information than the one before could have. :func:`next_stage` decides:

* **stop** when both 95 % cones are within ``target_cone_deg`` (:attr:`StopReason.TARGET`), or
  when less than ``min_stage_s`` of the acquisition budget is left (:attr:`StopReason.BUDGET`);
* an intermediate **stop-and-go** stage of ``stage_s`` while the estimate is still wide (a cone
  above ``sweep_cone_deg``) and the budget leaves room for a later stage;
* otherwise a **final stage** with the whole remaining budget, swept continuously
  (:func:`sweep_passes`: forward and back through the designed poses, every 100 Hz row recorded)
  when its predicted bound (:func:`sweep_bound`) is below the stop-and-go design's, else
  stop-and-go. A sweep is driven only if every move of its passes is a move of the designed sweep
  or that move backwards, sample by sample (:func:`retrace`): then it drives no point the design's
  population rule did not check; else the stage is stop-and-go.

All results are typed (:class:`NextStage`, :class:`StopReason`, :class:`StageKind`), for the
session's loop (``ankle_ocp.app.pipeline.sessions.Staged``, which drives each stage with the
product's own design, acquisition and identification) and its record.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
import numpy as np

from ankle_ocp.concurrency import casadi_serial
from ankle_ocp.chain import ChainError
from ankle_ocp.encoders import EncoderModel
from ankle_ocp.errors import SolverFailure
from ankle_ocp.limits import RigLimits
from ankle_ocp.moves import GimbalState, move_duration, move_to, rest_to_rest_path
from ankle_ocp.rom import Rom
from identification.candidates import chain_states
from identification.design import Design, prior_set
from identification.fisher import AxisPrior, axis_variances, information
from identification.sequential import acquired_information, estimate_population, prior_from_model, redesign_for_prior

#: the session stops when both 95 % cones are within this (deg)
TARGET_CONE_DEG = 0.2


class StopReason(str, Enum):
    TARGET = "target reached"       #: both 95 % cones within the target
    BUDGET = "budget spent"         #: too little of the acquisition budget left for another stage
    REFUSED = "next stage refused"  #: no next stage was shown safe for the patients the estimate allows


class StageKind(str, Enum):
    STOP_AND_GO = "stop-and-go"
    CONTINUOUS = "continuous"


@dataclass(frozen=True)
class StagePolicy:
    """How the session spends its budget (seconds of acquisition)."""

    target_cone_deg: float = TARGET_CONE_DEG
    first_s: float = 15.0           #: the population-safe first stage
    stage_s: float = 15.0           #: an intermediate stop-and-go stage
    min_stage_s: float = 8.0        #: no stage shorter than this
    #: an estimate with a cone wider than this gets an intermediate stop-and-go stage first (if the
    #: budget leaves room for one of ``stage_s`` and a final one of ``min_stage_s``)
    sweep_cone_deg: float = 1.0
    continuous: bool = True         #: allow continuous final stages


@dataclass(frozen=True)
class NextStage:
    """What the session does next: stop (``stop`` says why) or acquire ``poses_deg`` as ``kind``."""

    index: int                                   #: 1-based number of the stage proposed
    stop: StopReason | None
    kind: StageKind | None = None
    budget_s: float = 0.0
    poses_deg: np.ndarray | None = None          #: the poses to drive, in order (a sweep: its passes)
    arrival_s: np.ndarray | None = None          #: planned arrival at each
    design: Design | None = field(default=None, compare=False)
    predicted_sd_deg: dict | None = None         #: prior-RMS bound after this stage (this kind)
    alternative_sd_deg: dict | None = None       #: the same for the other kind, where compared
    cones_deg: dict | None = None                #: the estimate's 95 % cones it was decided on
    sweep_check: dict | None = None              #: the passes against the designed path (:func:`retrace`)

    @property
    def proceed(self) -> bool:
        return self.stop is None

    def record(self) -> dict:
        """JSON-ready summary (no arrays but the poses' count)."""
        return {"index": self.index, "stop": None if self.stop is None else self.stop.value,
                "kind": None if self.kind is None else self.kind.value, "budget_s": round(self.budget_s, 3),
                "poses": 0 if self.poses_deg is None else int(len(self.poses_deg)),
                "predicted_sd_deg": self.predicted_sd_deg, "alternative_sd_deg": self.alternative_sd_deg,
                "cones_deg": self.cones_deg,
                "sweep_check": self.sweep_check}


def sweep_passes(poses_deg: np.ndarray, limits: RigLimits, duration_s: float) -> np.ndarray:
    """The poses forward, back, forward ... in *whole passes* (a pass ends at the first or the last
    pose, the turning pose once), as many as fit ``duration_s`` with the move back to neutral: the
    sweep then leaves its last pose along a move the design checked (its return to neutral, or the
    reverse of its first move). At least one pass."""
    P = np.asarray(poses_deg, float).reshape(-1, 2)
    legs = [P] + [P[::-1][1:] if k % 2 else P[1:] for k in range(1, 1000)]
    out, t = [P], sweep_time(P, limits)
    for leg in legs[1:]:
        cand = np.vstack(out + [leg])
        t = sweep_time(cand, limits)
        if t > duration_s:
            break
        out.append(leg)
    return np.vstack(out)


#: a move of the passes retraces a designed move when no sample of it is further than this (deg) from that move's
RETRACE_TOL_DEG = 1e-6


def retrace(passes: np.ndarray, poses_deg: np.ndarray, limits: RigLimits) -> dict:
    """Is the sweep through ``passes`` (from neutral, back to neutral) made only of the moves of
    the designed sweep through ``poses_deg`` (neutral, the poses in order, neutral), each forward
    or backward? Checked sample by sample at the control period: a time-synchronised rest-to-rest
    move backwards passes through the same points (ruckig's profiles are symmetric), so such a
    sweep drives no point the design's path checks did not see. Returns ``retraces``, the moves
    compared and the largest deviation (deg)."""
    P = np.vstack([[0.0, 0.0], np.asarray(poses_deg, float).reshape(-1, 2), [0.0, 0.0]])
    designed = {(tuple(a), tuple(b)) for a, b in zip(P[:-1], P[1:])}
    Q = np.vstack([[0.0, 0.0], np.asarray(passes, float).reshape(-1, 2), [0.0, 0.0]])
    worst, legs = 0.0, 0
    for a, b in zip(Q[:-1], Q[1:]):
        key = (tuple(a), tuple(b))
        if key in designed:
            continue
        if (key[1], key[0]) not in designed:
            return {"retraces": False, "moves": legs, "max_deviation_deg": math.inf}
        fwd = move_to(GimbalState.at_rest(b), GimbalState.at_rest(a), limits).pos
        back = move_to(GimbalState.at_rest(a), GimbalState.at_rest(b), limits).pos[::-1]
        dev = float(np.abs(fwd - back).max()) if len(fwd) == len(back) else math.inf
        worst, legs = max(worst, dev), legs + 1
    return {"retraces": worst <= RETRACE_TOL_DEG, "moves": legs, "max_deviation_deg": worst}


def _arrivals(poses: np.ndarray, limits: RigLimits) -> np.ndarray:
    """Planned arrival time (s) at each pose of a sweep from neutral."""
    pts = np.vstack([[0.0, 0.0], poses])
    return np.cumsum([move_duration(a, b, limits, whole_periods=True) for a, b in zip(pts[:-1], pts[1:])])


def sweep_time(poses: np.ndarray, limits: RigLimits) -> float:
    """The sweep's time (s) from neutral through ``poses`` and back to neutral."""
    pts = np.vstack([[0.0, 0.0], poses, [0.0, 0.0]])
    return float(sum(move_duration(a, b, limits, whole_periods=True) for a, b in zip(pts[:-1], pts[1:])))


def sweep_bound(poses_deg: np.ndarray, limits: RigLimits, prior: AxisPrior, F0: np.ndarray | None = None,
                prior_kind: str = "cubature+mean", every: int = 1) -> dict:
    """Prior-RMS Cramér-Rao bound (deg) of a continuous sweep along ``poses_deg`` (with the
    information ``F0`` (k, p, p) already gathered, its axes' block): at each prior point the joint
    path every control period, read in the encoders' counts, each *distinct* reading counted once
    with uniform quantisation (what :func:`identification.combined.identify_combined` fits)."""
    enc = EncoderModel.paper()
    pts, w = prior_set(prior, prior_kind)
    _, path, _, _ = rest_to_rest_path(np.vstack([poses_deg, np.zeros((1, 2))]), limits)
    path = path[::every]
    step = enc.gimbal_step_deg
    vt = vs = 0.0
    for j, (ax, wj) in enumerate(zip(pts, w)):
        try:
            st = chain_states(ax, path, min_conditioning=0.0)
        except ChainError:
            return {"ttj": math.inf, "stj": math.inf}
        states, ok = st
        if not np.all(ok):
            return {"ttj": math.inf, "stj": math.inf}
        phi = np.degrees(states[:, 2])
        cells = np.column_stack([np.round(path / step), np.round(phi / enc.platform_step_deg)])
        _, first = np.unique(cells, axis=0, return_index=True)
        first = np.sort(first)
        readings = np.column_stack([np.round(path[first] / step) * step,
                                    np.round(phi[first] / enc.platform_step_deg) * enc.platform_step_deg])
        F = information(ax, readings[:, :2], enc, states[first])
        if F0 is not None:
            G = F0[j]
            F = F + (G[:4, :4] if G.shape[0] == 4 else G[:4, :4] - G[:4, 4:] @ np.linalg.solve(G[4:, 4:], G[4:, :4]))
        t2, s2 = axis_variances(np.linalg.inv(F), np.radians(ax))
        vt, vs = vt + wj * t2, vs + wj * s2
    ws = float(np.sum(w))
    return {"ttj": math.degrees(math.sqrt(vt / ws)), "stj": math.degrees(math.sqrt(vs / ws))}


def stop_reason(cones_deg: dict, remaining_s: float, policy: StagePolicy | None = None) -> StopReason | None:
    """Why the session stops now (both 95 % cones within the target, or too little budget left for
    a stage), or None: it goes on."""
    pol = policy or StagePolicy()
    if max(float(v) for v in cones_deg.values()) <= pol.target_cone_deg:
        return StopReason.TARGET
    if remaining_s < pol.min_stage_s:
        return StopReason.BUDGET
    return None


@casadi_serial
def next_stage(prior: AxisPrior, cones_deg: dict, done_poses_deg: np.ndarray, remaining_s: float, index: int,
               rom: Rom | None = None, limits: RigLimits | None = None, encoders: EncoderModel | None = None, *,
               side: str = "right", policy: StagePolicy | None = None, progress=None, **design_kw) -> NextStage:
    """The session's next stage after the estimate behind ``prior`` (:func:`identification.
    sequential.prior_from_identification` / ``prior_from_model``) with 95 % cones ``cones_deg``
    ({"ttj", "stj"}), the stop-and-go poses acquired so far (rig frame) and ``remaining_s`` of the
    budget; ``index`` is the number the stage would get. See the module docstring for the rule;
    a design the population rule refuses raises :class:`~ankle_ocp.errors.SolverFailure`."""
    pol = policy or StagePolicy()
    lim = limits or RigLimits()
    cones = {k: float(v) for k, v in cones_deg.items()}
    if (why := stop_reason(cones, remaining_s, pol)) is not None:
        return NextStage(index, why, cones_deg=cones)
    wide = max(cones.values()) > pol.sweep_cone_deg
    room = remaining_s >= pol.stage_s + pol.min_stage_s
    budget = pol.stage_s if (wide and room) else remaining_s
    final = budget >= remaining_s
    d = redesign_for_prior(prior, done_poses_deg, budget, rom, lim, encoders, side=side, start_deg=(0.0, 0.0),
                           progress=progress, **design_kw)
    sng = dict(d.expected_sd_deg)
    if not (final and pol.continuous):
        return NextStage(index, None, StageKind.STOP_AND_GO, budget, d.poses_deg, d.arrival_s, d, sng, cones_deg=cones)
    say = progress or (lambda text: None)
    # the sweep through the same poses (a left foot's in the right-foot frame of the prior)
    mirror = np.array([1.0, -1.0]) if side == "left" else np.ones(2)
    passes = sweep_passes(d.poses_deg, lim, budget)
    population = estimate_population(prior)
    done_r = np.asarray(done_poses_deg, float).reshape(-1, 2) * mirror
    F0 = acquired_information(population, done_r, encoders) if len(done_r) else None
    say("predicted bound of the continuous sweep")
    swp = sweep_bound(passes * mirror, lim, population, F0)
    if not (swp["ttj"] ** 2 + swp["stj"] ** 2 < sng["ttj"] ** 2 + sng["stj"] ** 2):
        return NextStage(index, None, StageKind.STOP_AND_GO, budget, d.poses_deg, d.arrival_s, d, sng, swp, cones)
    # the passes drive nothing the design's population rule did not check: every move is one of its
    # sweep's moves, or that move backwards (which retraces it)
    check = retrace(passes, d.poses_deg, lim)
    if not check["retraces"]:
        return NextStage(index, None, StageKind.STOP_AND_GO, budget, d.poses_deg, d.arrival_s, d, sng, swp, cones, check)
    return NextStage(index, None, StageKind.CONTINUOUS, budget, passes, _arrivals(passes, lim), d, swp, sng, cones,
                     check)
