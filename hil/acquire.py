"""Identification acquisition on a rig: ``acquire(rig, pattern_deg, out_path)`` → Session.

Stop-and-go over the pattern (``ankle_ocp.formats.pattern.parse_pattern``): for each pose a ruckig
jerk-limited move (:func:`ankle_ocp.moves.move_to`, within the rig limits) streamed at the
control rate, then wait until the encoders are steady (no count change on ψ, θ, φ for
``settle_ms``, ψ/θ within ``settle_tol_deg`` of the pose), and record that settled sample
(ψ, θ, φ, t_s). Each sample is appended to the session CSV and flushed as soon as it is taken, so
a fault or Ctrl-C loses nothing already recorded; the file starts with ``# rig_id: ...`` (what
``identify`` stores in the model) and other provenance comments. Every tick goes through the one
streaming loop (:mod:`hil.stream`: link, fault and motor checks, and the joint-space ``envelope``
on every setpoint and measured pose). On a stop of any cause (a tripped check, a rig error,
Ctrl-C, SIGTERM/SIGHUP, a full disk, any exception): :func:`hil.faultstop.stop_and_park` (soft
stop, then slowly back to neutral when the rig is healthy), motors off, a ``# stopped: ...``
comment, then :class:`~hil.executor.RunAborted` (exit 3) or the KeyboardInterrupt again (exit
130). At the end the rig goes back to neutral and the motors are disabled.

Where the gimbal rests inside its count matters for the reported uncertainty. The firmware switches
a motor off as soon as the count is within half a count of the command (``IN_POSITION_COUNTS``), so
a gimbal does not settle uniformly within the count: it stops close to the edge it entered by.
Moving straight to each pose (``approach="direct"``) leaves reading errors whose sign follows the
order of the poses; read as uniform quantisation, they bias the axes well beyond the reported sd. The
default ``approach="outward"`` therefore makes every sample the same kind of sample: each pose is
snapped to whole counts, and both gimbals go first to a pre-pose ``PRE_COUNTS`` counts nearer
neutral (from below for count 0; :func:`ankle_ocp.encoders.outward_route`, the route ``design``
checks against the ROM and times), wait until they are steady, then take one full-speed ruckig
step of ``PRE_COUNTS`` counts outward into their count. The motor is then
cut on entry and the gimbal coasts a consistent distance past the edge. The step is 6 counts (1.5°)
long because a shorter one does not forget where the gimbal sat inside its pre-pose count, and
leaves a pose-dependent coast that repeats every run, a bias the fit cannot average away. The telemetry tells which way each count
was entered, so a pose whose gimbal ended up entering from the other side is approached again the
same way, via the same pre-pose (flagged in a comment if it still does): acquire never stops
anywhere but on the designed route. The session says ``# servo_rest: edge-outward``;
:meth:`ankle_ocp.encoders.EncoderModel.for_session` reads it and ``identify`` estimates the rest offset
of each gimbal (the coast differs between the twin, the emulator and a real rig) together with the
axes, and the spread around it from the residuals, so the reported sd includes both. That costs one short extra move
per pose (which ``ankle-ocp design`` counts in its time budget) and makes the reported sd honest while cutting the axis error
several-fold.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ankle_ocp.encoders import PRE_COUNTS, entry_sides
from ankle_ocp.envelope import Envelope
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.session import ACQUIRED_BY, REST_COMMENT, Session, SessionWriter
from ankle_ocp.limits import RigLimits
from ankle_ocp.moves import GimbalState, move_to
from ankle_ocp.consistency import ModelConsistency
from hil.base import Rig, RigError, Telemetry, limit_ma
from hil.executor import RunAborted, limit_comment
from hil.faultstop import rig_error_reason, stop_and_park, stop_reason as fault_reason, stop_signals
from hil.stream import (Controls, OperatorStop, Stream, StreamConfig, StreamInput, StreamOutput, quiet_gc, rig_clock,
                        start_motion)

DEFAULT_SETTLE_MS = 150.0
DEFAULT_SETTLE_TOL_DEG = 0.3          #: a little more than one gimbal count (0.25°)
DEFAULT_SETTLE_TIMEOUT_S = 3.0
APPROACHES = ("outward", "direct")
#: what the session CSV says about where the gimbals rest (identify picks its measurement model by it)
APPROACH_COMMENT = {"outward": REST_COMMENT["edge-outward"], "direct": REST_COMMENT["edge-direct"]}
DEFAULT_APPROACH = "outward"
PRE_SETTLE_MS = 40.0                  #: steady time asked of the pre-pose (no sample is taken there)


def default_rig_id(rig: Rig) -> str:
    """``sim`` / ``emulator`` / ``serial:/dev/ttyACM0`` (the pty of an emulator is no identity)."""
    backend = getattr(rig.info, "backend", "") or type(rig).__name__
    kind = backend.split(":", 1)[0]
    return kind if kind in ("sim", "emulator") else backend


def check_pattern(pattern_deg: np.ndarray, limits, source: str = "--pattern") -> np.ndarray:
    p = np.asarray(pattern_deg, float)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0:
        raise BadInput("expected (psi, theta) poses", where=source)
    lo, hi = limits.lower_deg, limits.upper_deg
    for k, (a, b) in enumerate(p):
        for i, (name, x) in enumerate((("psi", a), ("theta", b))):
            if not (math.isfinite(x) and lo[i] <= x <= hi[i]):
                raise BadInput(f"pose {k + 1}: {name} = {x:g} deg is outside the rig range [{lo[i]:g}, {hi[i]:g}] deg",
                               where=source)
    return p


class _Placer:
    """Puts the gimbals at a pose through the stream and waits until they are steady."""

    def __init__(self, stream: Stream, inp: StreamInput, out: StreamOutput, step, approach: str,
                 settle_ms: float, settle_tol_deg: float, settle_timeout_s: float):
        self.stream, self.inp, self.out, self.step, self.approach = stream, inp, out, step, approach
        self.settle_ms, self.tol, self.timeout = settle_ms, settle_tol_deg, settle_timeout_s
        self.counts = None
        self.dir = [0, 0]

    def start(self, tm: Telemetry) -> None:
        self.out.cmd = GimbalState.at_rest([tm.psi_deg, tm.theta_deg])
        self.counts, self.dir = tm.counts, [0, 0]

    def _tick_done(self, _k=None) -> None:
        """After each tick: how each gimbal entered its count; a tripped check stops (RigError)."""
        tm = self.out.telemetry
        if self.counts is not None:
            for i in (0, 1):
                if tm.counts[i] != self.counts[i]:
                    self.dir[i] = 1 if tm.counts[i] > self.counts[i] else -1
        self.counts = tm.counts
        if self.out.stop is not None:
            raise RigError(self.out.stop)

    def go(self, target) -> None:
        inp, out = self.inp, self.out
        mv = move_to(out.cmd, GimbalState.at_rest(target), self.stream.config.limits, self.stream.dt)
        inp.phase = "move"
        if not self.stream.follow(inp, out, mv.pos[1:], mv.vel[1:], mv.acc[1:], self.stream.clock.now(),
                                  each=self._tick_done):
            raise RigError(out.stop)

    def settle(self, target, steady_ms: float | None = None) -> tuple[Telemetry, bool]:
        inp, out, clock = self.inp, self.out, self.stream.clock
        need = max(1, int(math.ceil((steady_ms or self.settle_ms) / 1000.0 / self.stream.dt)))
        t_end = clock.now() + self.timeout
        last_counts, steady = None, 0
        inp.phase, inp.target, inp.at, inp.wait_s = "settle", None, None, self.stream.dt
        while True:
            self.stream.update(inp, out)
            self._tick_done()
            tm = out.telemetry
            close = abs(tm.psi_deg - target[0]) <= self.tol and abs(tm.theta_deg - target[1]) <= self.tol
            steady = steady + 1 if (tm.counts == last_counts and close) else 0
            last_counts = tm.counts
            if steady >= need:
                return tm, True
            if clock.now() > t_end:
                return tm, False

    def place(self, target) -> tuple[Telemetry, bool, bool]:
        """Put the gimbals at ``target``; returns (settled telemetry, steady, approach as declared)."""
        if self.approach == "direct":
            self.go(target)
            tm, ok = self.settle(target)
            return tm, ok, True
        step = self.step
        goal_c = [int(round(target[i] / step[i])) for i in (0, 1)]
        goal = (goal_c[0] * step[0], goal_c[1] * step[1])
        d = [int(s) for s in entry_sides(goal_c)]
        # both gimbals via the pre-pose, the route design checked and timed (outward_route); a gimbal
        # that entered its count from the wrong side is approached again the same way
        pre = [goal[i] - d[i] * PRE_COUNTS * step[i] for i in (0, 1)]
        for _attempt in range(3):
            self.go(pre)
            self.settle(pre, PRE_SETTLE_MS)
            self.go(goal)
            tm, ok = self.settle(goal)
            good = all(tm.counts[i] == goal_c[i] and self.dir[i] == d[i] for i in (0, 1))
            if good or not ok:
                return tm, ok, good
        return tm, ok, False


def _session_head(rig: Rig, rig_id: str | None, pattern_name: str, n: int, settle_ms: float, settle_tol_deg: float,
                  approach: str, envelope: Envelope | None, comments: list[str] | None) -> list[str]:
    return ([f"rig_id: {rig_id or default_rig_id(rig)}",
             f"{ACQUIRED_BY}ankle-ocp acquire on {rig.info.backend if rig.info else '?'}; pattern {pattern_name} "
             f"({n} poses); settle {settle_ms:g} ms within {settle_tol_deg:g} deg",
             APPROACH_COMMENT[approach], envelope_comment(envelope)] + list(comments or []))


def envelope_comment(envelope: Envelope | None) -> str:
    """The session / run-log comment saying which joint-space envelope guarded the motion."""
    if envelope is None:
        return "envelope: none (no patient on the rig: only the rig range and the firmware's limits guard the motion)"
    return f"envelope: {envelope.describe()}"


def acquire(rig: Rig, pattern_deg, out_path: str | Path | None = None, *, limits=None,
            settle_ms: float = DEFAULT_SETTLE_MS, settle_tol_deg: float = DEFAULT_SETTLE_TOL_DEG,
            settle_timeout_s: float = DEFAULT_SETTLE_TIMEOUT_S, zero: bool = True, rig_id: str | None = None,
            comments: list[str] | None = None, pattern_name: str = "pattern", approach: str = DEFAULT_APPROACH,
            envelope: Envelope | None = None,
            on_sample: Callable[[int, Telemetry], None] | None = None,
            progress: Callable[[int, int], None] | None = None,
            echo: Callable[[str], None] | None = print, controls: Controls | None = None,
            consistency: ModelConsistency | None = None, current_limit_a: Sequence[float] | float | None = None
            ) -> Session:
    """Drive ``pattern_deg`` ((n, 2) ψ, θ) stop-and-go and return the settled samples (see the
    module docstring). ``envelope`` (e.g. :class:`~ankle_ocp.envelope.PopulationEnvelope`) checks
    every setpoint and measured pose; ``consistency`` whether the foot moves as a model of it
    predicts; ``current_limit_a`` each motor's limit sent with the bounds (default
    :data:`hil.base.DEFAULT_CURRENT_LIMIT_A`); ``on_sample(i, telemetry)`` is called after each sample;
    ``controls``: a stop request and a telemetry observer (:class:`hil.stream.Controls`; after an
    operator's stop the :class:`~hil.stream.OperatorStop` carries the samples so far as ``partial``)."""
    if approach not in APPROACHES:
        raise BadInput(f"unknown approach {approach!r}; expected one of {', '.join(APPROACHES)}", where="--approach")
    limits = limits or RigLimits()
    pattern = check_pattern(pattern_deg, limits)
    dt = limits.dt
    clock = rig_clock(rig)
    rows: list[tuple[float, float, float, float]] = []
    unsettled: list[int] = []
    off_approach: list[int] = []
    writer: SessionWriter | None = None
    stop_reason: str | None = None
    after = ""
    interrupted = False
    cause: BaseException | None = None
    cfg = StreamConfig(limits, envelope, tracking_limit_deg=None, check_range=False, consistency=consistency,
                       current_limit_a=tuple(x / 1000.0 for x in limit_ma(current_limit_a)))
    inp, out = StreamInput(), StreamOutput()

    with stop_signals(), quiet_gc(), rig:
        cpr = rig.info.counts_per_rev if rig.info else (1440, 1440, 4096)
        head = _session_head(rig, rig_id, pattern_name, len(pattern), settle_ms, settle_tol_deg, approach, envelope,
                             comments) + [limit_comment(cfg)]
        if consistency is not None:
            head.append(f"model consistency: {consistency.describe()}")
        if out_path is not None:
            writer = SessionWriter(Path(out_path), head)
        t0 = clock.now()
        stream = Stream(rig, cfg, clock, None, dt, controls)
        placer = _Placer(stream, inp, out, (360.0 / cpr[0], 360.0 / cpr[1]), approach, settle_ms, settle_tol_deg,
                         settle_timeout_s)
        try:
            try:
                if progress is not None:    # the front end's first report (a display to start) while the motors are off
                    progress(0, len(pattern))
                # session bounds: the pattern's box, the start pose and neutral (where it ends)
                tm = start_motion(rig, clock, dt, zero, np.vstack([pattern, [(0.0, 0.0)]]), cfg.current_limit_a)
                out.telemetry = tm
                placer.start(tm)
                for i, target in enumerate(pattern):
                    tm, ok, as_declared = placer.place(target)
                    if not ok:
                        unsettled.append(i + 1)
                    if not as_declared:
                        off_approach.append(i + 1)
                    row = (tm.psi_deg, tm.theta_deg, tm.phi_deg, clock.now() - t0)
                    rows.append(row)
                    if writer is not None:
                        writer.sample(*row)
                        if not ok:
                            writer.comment(f"sample {i + 1} not steady within {settle_timeout_s:g} s")
                        if not as_declared:
                            writer.comment(f"sample {i + 1} did not enter its count from the declared side")
                    if on_sample is not None:
                        on_sample(i, tm)
                    if progress is not None:
                        progress(i + 1, len(pattern))
                placer.go((0.0, 0.0))
                rig.disable()
            except RigError as exc:
                stop_reason = rig_error_reason(stream, inp, out, exc)
            except (KeyboardInterrupt, Exception) as exc:   # Ctrl-C, SIGTERM/SIGHUP, disk full, a bug: hil.faultstop
                interrupted, cause, stop_reason = isinstance(exc, KeyboardInterrupt), exc, fault_reason(exc)
            if stop_reason is not None:
                after = stop_and_park(stream, inp, out)
                if writer is not None:
                    writer.comment(f"after the stop: {after}")
                try:
                    rig.disable()
                except RigError:
                    pass
        finally:
            if writer is not None:
                if stop_reason is not None:
                    writer.comment(f"stopped after {len(rows)} of {len(pattern)} samples: {stop_reason}")
                writer.close()

    arr = np.array(rows, float).reshape(-1, 4)
    session = Session(arr[:, 0], arr[:, 1], arr[:, 2], None, arr[:, 3], source=str(out_path or "acquire"),
                      comments=head)
    if echo is not None:
        msg = f"recorded {len(rows)} of {len(pattern)} samples in {clock.now() - t0:.1f} s"
        if unsettled:
            msg += f" ({len(unsettled)} not steady within {settle_timeout_s:g} s: {unsettled})"
        if off_approach:
            msg += f" ({len(off_approach)} not entered from the declared side: {off_approach})"
        echo(msg + (f" -> {out_path}" if out_path is not None else ""))
    if interrupted:
        if isinstance(cause, OperatorStop):
            cause.partial = session
        raise cause
    if stop_reason is not None:
        parked = ", back at neutral" if after.endswith("back to neutral") else ""
        raise RunAborted(f"acquisition stopped after {len(rows)} of {len(pattern)} samples: {stop_reason}; "
                         f"soft stop done{parked}, motors disabled"
                         + (f"; the samples so far are in {out_path}" if out_path is not None else ""),
                         reason=stop_reason)
    return session
