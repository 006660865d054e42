"""Identification acquisition on a rig: ``acquire(rig, pattern_deg, out_path)`` → Session.

Stop-and-go over the pattern (``hil.patterns.parse_pattern``): for each pose a ruckig
jerk-limited move (:func:`trajectories.moves.move_to`, within the rig limits) streamed at the
control rate, then wait until the encoders are steady (no count change on ψ, θ, φ for
``settle_ms``, ψ/θ within ``settle_tol_deg`` of the pose), and record that settled sample
(ψ, θ, φ, t_s). Each sample is appended to the session CSV and flushed as soon as it is taken, so
a fault or Ctrl-C loses nothing already recorded; the file starts with ``# rig_id: ...`` (what
``identify`` stores in the model) and other provenance comments. On a fault, a rig error or
Ctrl-C: soft stop from the commanded state, motors off, a ``# stopped: ...`` comment, then
:class:`~hil.executor.RunAborted` (exit 3) or the KeyboardInterrupt again (exit 130). At the end
the rig goes back to neutral and the motors are disabled.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable

import numpy as np

from ankle_ocp.errors import BadInput
from hil.executor import RunAborted, rig_clock, soft_stop_rig
from hil.rig import Rig, RigError, Telemetry
from identification.session import Session

DEFAULT_SETTLE_MS = 150.0
DEFAULT_SETTLE_TOL_DEG = 0.3          #: a little more than one gimbal count (0.25°)
DEFAULT_SETTLE_TIMEOUT_S = 3.0


def default_rig_id(rig: Rig) -> str:
    """``sim`` / ``emulator`` / ``serial:/dev/ttyACM0`` (the pty of an emulator is no identity)."""
    backend = getattr(rig.info, "backend", "") or type(rig).__name__
    kind = backend.split(":", 1)[0]
    return kind if kind in ("sim", "emulator") else backend


class _SessionWriter:
    def __init__(self, path: Path, comments: list[str]):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "w", newline="")
        for c in comments:
            self._f.write(f"# {c}\n")
        self._f.write("psi_deg,theta_deg,phi_deg,t_s\n")
        self._sync()

    def _sync(self) -> None:
        self._f.flush()
        try:
            os.fsync(self._f.fileno())
        except OSError:
            pass

    def sample(self, psi: float, theta: float, phi: float, t: float) -> None:
        self._f.write(f"{psi:.6f},{theta:.6f},{phi:.6f},{t:.6f}\n")
        self._sync()

    def comment(self, text: str) -> None:
        self._f.write(f"# {text}\n")
        self._sync()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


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
            comments: list[str] | None = None, pattern_name: str = "pattern",
            on_sample: Callable[[int, Telemetry], None] | None = None,
            progress: Callable[[int, int], None] | None = None,
            echo: Callable[[str], None] | None = print) -> Session:
    """Drive ``pattern_deg`` ((n, 2) ψ, θ) stop-and-go and return the settled samples (see the
    module docstring). ``on_sample(i, telemetry)`` is called after each recorded sample."""
    from trajectories.limits import RigLimits
    from trajectories.moves import GimbalState, move_to

    limits = limits or RigLimits()
    pattern = check_pattern(pattern_deg, limits)
    dt = limits.dt
    clock = rig_clock(rig)
    rows: list[tuple[float, float, float, float]] = []
    unsettled: list[int] = []
    state = {"cmd": GimbalState()}
    writer: _SessionWriter | None = None
    stop_reason: str | None = None
    interrupted = False

    with rig:
        rid = rig_id or default_rig_id(rig)
        head = [f"rig_id: {rid}",
                f"acquired by ankle-ocp acquire on {rig.info.backend if rig.info else '?'}; pattern {pattern_name} "
                f"({len(pattern)} poses); settle {settle_ms:g} ms within {settle_tol_deg:g} deg"]
        head += list(comments or [])
        if out_path is not None:
            writer = _SessionWriter(Path(out_path), head)
        t0 = clock.now()

        def check(tm: Telemetry) -> None:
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

        def settle(target) -> tuple[Telemetry, bool]:
            need = max(1, int(math.ceil(settle_ms / 1000.0 / dt)))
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

        try:
            try:
                tm = rig.telemetry()
                if tm.fault:
                    rig.clear_fault()
                if zero:
                    rig.disable()
                    rig.zero()
                rig.enable()
                clock.sleep(2 * dt)
                rig.heartbeat()
                tm = rig.telemetry()
                state["cmd"] = GimbalState.at_rest([tm.psi_deg, tm.theta_deg])
                for i, target in enumerate(pattern):
                    go(target)
                    tm, ok = settle(target)
                    if not ok:
                        unsettled.append(i + 1)
                    row = (tm.psi_deg, tm.theta_deg, tm.phi_deg, clock.now() - t0)
                    rows.append(row)
                    if writer is not None:
                        writer.sample(*row)
                        if not ok:
                            writer.comment(f"sample {i + 1} not steady within {settle_timeout_s:g} s")
                    if on_sample is not None:
                        on_sample(i, tm)
                    if progress is not None:
                        progress(i + 1, len(pattern))
                go((0.0, 0.0))
                rig.disable()
            except RigError as exc:
                stop_reason = str(exc)
            except KeyboardInterrupt:
                interrupted = True
                stop_reason = "interrupted (Ctrl-C)"
            if stop_reason is not None:
                soft_stop_rig(rig, clock, state["cmd"], limits, dt)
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
        echo(msg + (f" -> {out_path}" if out_path is not None else ""))
    if interrupted:
        raise KeyboardInterrupt
    if stop_reason is not None:
        raise RunAborted(f"acquisition stopped after {len(rows)} of {len(pattern)} samples: {stop_reason}; "
                         f"soft stop done, motors disabled"
                         + (f"; the samples so far are in {out_path}" if out_path is not None else ""))
    return session
