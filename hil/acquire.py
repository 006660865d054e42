"""Identification acquisition on a rig: ``acquire(rig, pattern_deg, out_path)`` → Session.

Stop-and-go over the pattern (``ankle_ocp.formats.pattern.parse_pattern``): for each pose a ruckig
jerk-limited move (:func:`ankle_ocp.moves.move_to`, within the rig limits) streamed at the
control rate, then wait until the encoders are steady (no count change on ψ, θ, φ for
``settle_ms``, ψ/θ within ``settle_tol_deg`` of the pose), and record that settled sample
(ψ, θ, φ, t_s). Each sample is appended to the session CSV and flushed as soon as it is taken, so
a fault or Ctrl-C loses nothing already recorded; the file starts with ``# rig_id: ...`` (what
``identify`` stores in the model) and other provenance comments. On a fault, a rig error or
Ctrl-C (and SIGTERM/SIGHUP, a full disk, any exception: :mod:`hil.faultstop`, which then also
returns the rig to neutral): soft stop from the commanded state, motors off, a ``# stopped: ...`` comment, then
:class:`~hil.executor.RunAborted` (exit 3) or the KeyboardInterrupt again (exit 130). At the end
the rig goes back to neutral and the motors are disabled.

Where the gimbal rests inside its count matters for the reported uncertainty. The firmware switches
a motor off as soon as the count is within half a count of the command (``IN_POSITION_COUNTS``), so
a gimbal does not settle uniformly within the count: it stops close to the edge it entered by.
Moving straight to each pose (``approach="direct"``) leaves reading errors whose sign follows the
order of the poses; read as uniform quantisation, they bias the axes well beyond the reported sd. The
default ``approach="outward"`` therefore makes every sample the same kind of sample: each pose is
snapped to whole counts, and every gimbal that has to move goes first to a pre-pose
``PRE_COUNTS`` counts nearer neutral (from below for count 0), waits until it is steady, then takes
one full-speed ruckig step of ``PRE_COUNTS`` counts outward into its count. The motor is then
cut on entry and the gimbal coasts a consistent distance past the edge. The step is 6 counts (1.5°)
long because a shorter one does not forget where the gimbal sat inside its pre-pose count, and
leaves a pose-dependent coast that repeats every run, a bias the fit cannot average away. The telemetry tells which way each count
was entered, so a gimbal that ended up entering from the other side is approached again (and
flagged in a comment if it still does). The session says ``# servo_rest: edge-outward``;
:meth:`ankle_ocp.encoders.EncoderModel.for_session` reads it and ``identify`` estimates the rest offset
of each gimbal (the coast differs between the twin, the emulator and a real rig) together with the
axes, and the spread around it from the residuals, so the reported sd includes both. That costs one short extra move
per pose (which ``ankle-ocp design`` counts in its time budget) and makes the reported sd honest while cutting the axis error
several-fold.
"""
from __future__ import annotations

import math
import os  # noqa: F401  (tests slow down os.fsync through hil.acquire.os; the session's fsync is os.fsync)
import threading
from pathlib import Path
from typing import Callable

import numpy as np

from ankle_ocp.encoders import PRE_COUNTS
from ankle_ocp.errors import BadInput
from ankle_ocp.formats.csvtext import RowFile
from ankle_ocp.formats.session import REST_COMMENT, Session
from ankle_ocp.limits import RigLimits
from ankle_ocp.moves import GimbalState, move_to
from hil.base import BOUNDS_MARGIN_DEG, Rig, RigError, Telemetry, bounds_for
from hil.executor import RunAborted, rig_clock, soft_stop_rig
from hil.faultstop import host_side, park, stop_reason as fault_reason, stop_signals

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


class SessionWriter:
    """The session CSV, written row by row while the rig moves.

    Rows go to the OS at once, whole (:class:`~ankle_ocp.formats.csvtext.RowFile`: a crash of this
    process or a full disk loses none already written, and never leaves half a row), and to the
    disk from a background thread. Why not fsync in line: an fsync can take hundreds of
    milliseconds while the disk is busy (ext4 commits other files' pending data with its journal,
    e.g. right after a large install), and the control loop waiting for it sends no frame
    meanwhile; past the firmware's 200 ms communication watchdog the motors are cut
    mid-acquisition. :meth:`close` writes ``# complete: N samples`` and waits for the last fsync.
    A write that fails raises :class:`~ankle_ocp.errors.RecordingFailed` once (the caller soft-stops)."""

    def __init__(self, path: Path, comments: list[str]):
        self.path = path
        self._f = RowFile(path, "session")
        self._want = threading.Event()
        self._closing = False
        self._f.write("".join(f"# {c}\n" for c in comments) + "psi_deg,theta_deg,phi_deg,t_s\n")
        self._syncer = threading.Thread(target=self._sync_loop, name="session-fsync", daemon=True)
        self._syncer.start()
        self._want.set()

    def _sync_loop(self) -> None:
        while True:
            self._want.wait()
            self._want.clear()
            if self._closing:
                return
            self._f.fsync()

    def _sync(self) -> None:
        """To the OS now, to the disk soon (the syncer thread)."""
        self._f.flush()
        self._want.set()

    def sample(self, psi: float, theta: float, phi: float, t: float, sync: bool = True) -> None:
        """Append one row; on its way to the disk unless ``sync=False`` (then :meth:`flush`)."""
        self._f.write(f"{psi:.6f},{theta:.6f},{phi:.6f},{t:.6f}\n", now=False, rows=1)
        if sync:
            self._sync()

    def flush(self, sync: bool = False) -> None:
        """Hand the rows written so far to the OS (a crash of this process loses none), and send
        them on to the disk with ``sync``."""
        if sync:
            self._sync()
        else:
            self._f.flush()

    @property
    def rows(self) -> int:
        return self._f.rows

    def comment(self, text: str) -> None:
        self._f.write(f"# {text}\n", quiet=True)
        self._want.set()

    def close(self) -> None:
        """Mark complete, wait for the syncer, fsync what is left and close (after the motion)."""
        if self._f.closed:
            return
        self._closing = True
        self._want.set()
        self._syncer.join()
        self._f.flush(quiet=True)
        self._f.close(f"# complete: {self.rows} samples\n")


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


def acquire(rig: Rig, pattern_deg, out_path: str | Path | None = None, *, limits=None,
            settle_ms: float = DEFAULT_SETTLE_MS, settle_tol_deg: float = DEFAULT_SETTLE_TOL_DEG,
            settle_timeout_s: float = DEFAULT_SETTLE_TIMEOUT_S, zero: bool = True, rig_id: str | None = None,
            comments: list[str] | None = None, pattern_name: str = "pattern", approach: str = DEFAULT_APPROACH,
            on_sample: Callable[[int, Telemetry], None] | None = None,
            progress: Callable[[int, int], None] | None = None,
            echo: Callable[[str], None] | None = print) -> Session:
    """Drive ``pattern_deg`` ((n, 2) ψ, θ) stop-and-go and return the settled samples (see the
    module docstring). ``on_sample(i, telemetry)`` is called after each recorded sample."""
    if approach not in APPROACHES:
        raise BadInput(f"unknown approach {approach!r}; expected one of {', '.join(APPROACHES)}", where="--approach")
    limits = limits or RigLimits()
    pattern = check_pattern(pattern_deg, limits)
    dt = limits.dt
    clock = rig_clock(rig)
    rows: list[tuple[float, float, float, float]] = []
    unsettled: list[int] = []
    off_approach: list[int] = []
    state = {"cmd": GimbalState(), "counts": None, "dir": [0, 0]}
    writer: SessionWriter | None = None
    stop_reason: str | None = None
    interrupted = False
    cause: BaseException | None = None

    with stop_signals(), rig:
        rid = rig_id or default_rig_id(rig)
        cpr = rig.info.counts_per_rev if rig.info else (1440, 1440, 4096)
        step = (360.0 / cpr[0], 360.0 / cpr[1])
        head = [f"rig_id: {rid}",
                f"acquired by ankle-ocp acquire on {rig.info.backend if rig.info else '?'}; pattern {pattern_name} "
                f"({len(pattern)} poses); settle {settle_ms:g} ms within {settle_tol_deg:g} deg",
                APPROACH_COMMENT[approach]]
        head += list(comments or [])
        if out_path is not None:
            writer = SessionWriter(Path(out_path), head)
        t0 = clock.now()

        def observe(tm: Telemetry) -> None:
            """Track the direction of each gimbal's last count change (how it entered its count)."""
            last = state["counts"]
            if last is not None:
                for i in (0, 1):
                    if tm.counts[i] != last[i]:
                        state["dir"][i] = 1 if tm.counts[i] > last[i] else -1
            state["counts"] = tm.counts

        def check(tm: Telemetry) -> None:
            observe(tm)
            age = clock.now() - tm.host_time_s
            if age > 0.3:
                raise RigError(f"link lost: no telemetry for {age:.2f} s")
            if tm.fault:
                raise RigError(f"rig fault latched: {', '.join(tm.fault_names)} (motors cut by the firmware)")
            if not tm.enabled:
                raise RigError("the motors were disabled by the rig")

        def go(target) -> None:
            mv = move_to(state["cmd"], GimbalState.at_rest(target), limits, dt)
            t_begin = clock.now()
            for j in range(1, len(mv.pos)):
                clock.sleep_until(t_begin + (j - 1) * dt)
                rig.send_setpoint(float(mv.pos[j, 0]), float(mv.pos[j, 1]), dt)
                state["cmd"] = GimbalState(mv.pos[j].copy(), mv.vel[j].copy(), mv.acc[j].copy())
                check(rig.telemetry())

        def settle(target, steady_ms: float = settle_ms) -> tuple[Telemetry, bool]:
            need = max(1, int(math.ceil(steady_ms / 1000.0 / dt)))
            t_end = clock.now() + settle_timeout_s
            last_counts, steady = None, 0
            tm = rig.telemetry()
            while True:
                clock.sleep(dt)
                rig.heartbeat()
                tm = rig.telemetry()
                check(tm)
                close = (abs(tm.psi_deg - target[0]) <= settle_tol_deg
                         and abs(tm.theta_deg - target[1]) <= settle_tol_deg)
                steady = steady + 1 if (tm.counts == last_counts and close) else 0
                last_counts = tm.counts
                if steady >= need:
                    return tm, True
                if clock.now() > t_end:
                    return tm, False

        def place(target) -> tuple[Telemetry, bool, bool]:
            """Put the gimbals at ``target``; returns (settled telemetry, steady, approach as declared)."""
            if approach == "direct":
                go(target)
                tm, ok = settle(target)
                return tm, ok, True
            goal_c = [int(round(target[i] / step[i])) for i in (0, 1)]
            goal = (goal_c[0] * step[0], goal_c[1] * step[1])
            d = [1 if c >= 0 else -1 for c in goal_c]
            force = [False, False]
            for _attempt in range(3):
                cur = state["counts"]
                pre = list(goal)
                moving = [False, False]
                for i in (0, 1):
                    here = cur is not None and cur[i] == goal_c[i] and state["dir"][i] == d[i]
                    if force[i] or not here:
                        pre[i] = goal[i] - d[i] * PRE_COUNTS * step[i]
                        moving[i] = True
                if any(moving):
                    go(pre)
                    settle(pre, PRE_SETTLE_MS)
                go(goal)
                tm, ok = settle(goal)
                good = [tm.counts[i] == goal_c[i] and state["dir"][i] == d[i] for i in (0, 1)]
                if all(good) or not ok:
                    return tm, ok, all(good)
                force = [not g for g in good]
            return tm, ok, False

        try:
            try:
                tm = rig.telemetry()
                if tm.fault or zero:
                    rig.disable()
                    with rig.homing():                 # ZERO / CLEAR_FAULT only in the homing state
                        if tm.fault:
                            rig.clear_fault()
                        if zero:
                            rig.zero()
                here0 = (0.0, 0.0) if zero else (tm.psi_deg, tm.theta_deg)
                # session bounds: the pattern's box, the start pose and neutral (where it ends)
                rig.set_bounds(*bounds_for(np.vstack([pattern, [here0], [(0.0, 0.0)]]), BOUNDS_MARGIN_DEG,
                                           clip=rig.info.limit_deg if rig.info else None))
                rig.enable()
                clock.sleep(2 * dt)
                rig.heartbeat()
                tm = rig.telemetry()
                state["cmd"] = GimbalState.at_rest([tm.psi_deg, tm.theta_deg])
                state["counts"], state["dir"] = tm.counts, [0, 0]
                for i, target in enumerate(pattern):
                    tm, ok, as_declared = place(target)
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
                go((0.0, 0.0))
                rig.disable()
            except RigError as exc:
                stop_reason = str(exc)
            except (KeyboardInterrupt, Exception) as exc:   # Ctrl-C, SIGTERM/SIGHUP, disk full, a bug: hil.faultstop
                interrupted, cause, stop_reason = isinstance(exc, KeyboardInterrupt), exc, fault_reason(exc)
            if stop_reason is not None:
                soft_stop_rig(rig, clock, state["cmd"], limits, dt)
                if host_side(cause):
                    park(rig, clock, limits, dt)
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
        raise cause
    if stop_reason is not None:
        raise RunAborted(f"acquisition stopped after {len(rows)} of {len(pattern)} samples: {stop_reason}; "
                         f"soft stop done, motors disabled"
                         + (f"; the samples so far are in {out_path}" if out_path is not None else ""))
    return session
