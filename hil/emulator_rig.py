"""The real firmware on an emulated ATmega2560 with a simulated plant (hil/emulator/).

``EmulatorRig(sim_axes=(10, 79, 42, 22))`` builds the firmware and the emulator on first use
(``make -C hil emulator``), starts ``hil/build/emulator/ankle_emu`` as a subprocess, reads the pty
path from its first stdout line and then talks to the firmware over that pty exactly like
:class:`~hil.serial_rig.SerialRig` talks to a real board.

Ground truth and test hooks go over the emulator's stdin/stdout control channel
(hil/emulator/README.md): :meth:`truth` (true gimbal angles, φ, motor voltages, ...),
:meth:`set_button` (patient stop button), :meth:`block` (jam a gimbal), :meth:`sense` (a broken,
shorted or under-reading current sense), :meth:`link` (cut the serial link both ways). ``start_deg`` powers the board up with the gimbals there (the firmware's
counts start at 0 wherever the plant stands, as after a reset of a real board).

``foot_rom`` (a :class:`~ankle_ocp.rom.Rom`) is the hidden foot's range of motion, as for
:class:`~hil.sim_rig.SimRig`: beyond it the emulator's foot resists with the twin's passive moment
through the chain and the worm gears until the motors stall; ``side`` is the foot in the rig (it
sets which way is inversion and dorsiflexion). ``None`` (default) models no ROM.
"""
from __future__ import annotations

import mmap
import os
import queue
import select
import struct
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Sequence

from ankle_ocp.model import SIDES
from ankle_ocp.rom import Rom
from hil.base import DEFAULT_SIM_AXES, FirmwareInfo, RigError
from hil.serial_rig import SerialRig

HIL_DIR = Path(__file__).resolve().parent
EMULATOR_BIN = HIL_DIR / "build" / "emulator" / "ankle_emu"
FIRMWARE_ELF = HIL_DIR / "build" / "firmware" / "ankle_rig.elf"

_build_lock = threading.Lock()
_built = False


def build_emulator(force: bool = False) -> None:
    """Run ``make -C hil emulator`` once per process (raises RigError if it fails)."""
    global _built
    with _build_lock:
        if _built and not force:
            return
        try:
            proc = subprocess.run(["make", "-s", "-C", str(HIL_DIR), "emulator"],
                                  capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise RigError(f"could not build the emulator (make -C {HIL_DIR} emulator): {exc}")
        if proc.returncode != 0 or not EMULATOR_BIN.exists() or not FIRMWARE_ELF.exists():
            tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
            raise RigError(f"building the emulator failed (make -C {HIL_DIR} emulator, exit "
                           f"{proc.returncode}):\n{tail}")
        _built = True


class EmulatorClock:
    """The emulated board's own time, for the host to schedule on (``rig.clock``, see
    :func:`hil.stream.rig_clock`); telemetry is stamped on it too.

    simavr does not always keep real time: a slow or loaded machine runs the firmware at 0.6-0.9x.
    A host pacing its 100 Hz setpoints on the wall clock then sends them faster than the firmware's
    time, so a plan runs faster than planned there (steps refused as too fast, a foot met faster,
    tracking off by the difference). On this clock the host follows the board instead. Where the
    board's time stops for longer than :attr:`STALL_S` (the emulator stopped, or gone) it goes on
    at the wall clock's rate, so the host never waits for a board that froze."""

    realtime = True
    STALL_S = 0.25

    def __init__(self):
        self._lock = threading.Lock()
        self._mm: mmap.mmap | None = None
        self._t = 0.0                       # the last time returned
        self._sim: float | None = None      # the board's time at the last advance
        self._wall = time.monotonic()       # the wall time of the last call
        self._adv = self._wall              # the wall time of the board's last advance

    def attach(self, path: str) -> None:
        """Follow the time a (new) emulator process writes to ``path``."""
        with open(path, "rb") as f:
            mm = mmap.mmap(f.fileno(), struct.calcsize("d"), access=mmap.ACCESS_READ)
        with self._lock:
            self._detach()
            self._mm, self._sim = mm, None

    def detach(self) -> None:
        with self._lock:
            self._detach()

    def _detach(self) -> None:
        if self._mm is not None:
            self._mm.close()
            self._mm = None

    def now(self) -> float:
        with self._lock:
            wall = time.monotonic()
            sim = struct.unpack_from("d", self._mm, 0)[0] if self._mm is not None else None
            if sim is not None and self._sim is not None and sim > self._sim:
                self._t += sim - self._sim
                self._adv = wall
            elif wall - self._adv > self.STALL_S:
                self._t += wall - max(self._wall, self._adv + self.STALL_S)
            if sim is not None:
                self._sim = sim
            self._wall = wall
            return self._t

    def observe(self, board_s: float, wall: float | None = None) -> None:
        """A telemetry frame's stamp: nothing to learn, this clock reads the board's time itself."""

    def settle(self, timeout_s: float) -> None:
        """Nothing to measure first (see :meth:`observe`)."""

    def sleep_until(self, t: float) -> None:
        while (d := t - self.now()) > 0:
            time.sleep(d)                   # the board's time never runs ahead of the wall clock's

    def sleep(self, dt: float) -> None:
        self.sleep_until(self.now() + max(0.0, dt))

    def board_sleep(self, dt: float, timeout_s: float = 30.0) -> None:
        """Wait until the board itself has run ``dt`` s, however long the OS stalls it (no wall-clock
        fallback; at most ``timeout_s`` of wall time): for a test whose bytes must reach the
        firmware no faster than it runs."""
        def board() -> float:
            with self._lock:
                if self._mm is None:
                    raise RuntimeError("the emulator clock is not attached")
                return struct.unpack_from("d", self._mm, 0)[0]

        end, deadline = board() + dt, time.monotonic() + timeout_s
        while board() < end:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the emulated board did not run {dt:g} s within {timeout_s:g} s")
            time.sleep(0.001)


class EmulatorRig(SerialRig):
    """Rig back-end: firmware under simavr + simulated plant and patient."""

    backend_name = "emulator"

    def __init__(self, sim_axes: Sequence[float] | None = None, backlash_deg: float = 0.0,
                 speed: float = 1.0, build: bool = True, emulator: str | os.PathLike | None = None,
                 firmware: str | os.PathLike | None = None, start_deg: Sequence[float] = (0.0, 0.0),
                 foot_rom: Rom | None = None, side: str = "right", **serial_kwargs):
        super().__init__(port="", **serial_kwargs)
        self.sim_axes = tuple(float(x) for x in (sim_axes or DEFAULT_SIM_AXES))
        if len(self.sim_axes) != 4:
            raise RigError(f"sim_axes needs 4 angles (TZ, TY, PZ, PY), got {sim_axes!r}")
        self.backlash_deg = float(backlash_deg)
        self.speed = float(speed)
        self.start_deg = (float(start_deg[0]), float(start_deg[1]))   #: the plant's pose at power-up (counts 0 there)
        if side not in SIDES:
            raise RigError(f"side must be one of {SIDES}, got {side!r}")
        self.foot_rom = foot_rom        #: the hidden foot's ROM (None: no foot resistance modelled)
        self.side = side
        self.build = build
        self.emulator_bin = Path(emulator) if emulator else EMULATOR_BIN
        self.firmware_elf = Path(firmware) if firmware else FIRMWARE_ELF
        self.proc: subprocess.Popen | None = None
        self._ctl_lock = threading.Lock()
        self._lines: queue.Queue[str] = queue.Queue()
        self._stderr = None
        self._out_thread: threading.Thread | None = None
        self.clock = EmulatorClock()
        self._clock_file: str | None = None

    # ---- process -------------------------------------------------------------------------
    def start(self) -> str:
        """Start the emulator process (if not running); return the pty path."""
        if self.proc is not None and self.proc.poll() is None:
            return self.port
        if self.build:
            build_emulator()
        for p in (self.emulator_bin, self.firmware_elf):
            if not Path(p).exists():
                raise RigError(f"{p} does not exist (run make -C {HIL_DIR} emulator)")
        cmd = [str(self.emulator_bin), str(self.firmware_elf),
               "--sim-axes", ",".join(f"{a:g}" for a in self.sim_axes),
               "--backlash-deg", f"{self.backlash_deg:g}", "--speed", f"{self.speed:g}",
               "--start-deg", f"{self.start_deg[0]!r},{self.start_deg[1]!r}"]
        fd, self._clock_file = tempfile.mkstemp(prefix="ankle_emu_clock_")
        os.close(fd)
        cmd += ["--clock-file", self._clock_file]
        if self.foot_rom is not None:
            r = self.foot_rom
            cmd += ["--foot-rom", f"{r.df!r},{r.pf!r},{r.inv!r},{r.ev!r}", "--side", self.side]
        self._stderr = tempfile.TemporaryFile(mode="w+")
        # own session: a Ctrl-C at the terminal reaches the host only, which then stops the
        # motors softly through the (still running) firmware; the emulator exits when stdin closes
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._stderr, text=True, bufsize=1, start_new_session=True)
        first = ""
        deadline = time.monotonic() + 10.0
        while not first.startswith("PTY ") and time.monotonic() < deadline:
            r, _, _ = select.select([self.proc.stdout], [], [], deadline - time.monotonic())
            first = self.proc.stdout.readline() if r else ""
            if not first:
                break
        if not first.startswith("PTY "):
            err = self._stderr_text()
            self._kill()
            raise RigError(f"emulator did not start ({' '.join(cmd)}): "
                           f"{first.strip() or 'no output'} {err}")
        self.port = first.split(None, 1)[1].strip()
        self.clock.attach(self._clock_file)
        self._out_thread = threading.Thread(target=self._out_loop, name="emu-stdout", daemon=True)
        self._out_thread.start()
        return self.port

    def _stderr_text(self) -> str:
        try:
            self._stderr.seek(0)
            return self._stderr.read()[-2000:]
        except Exception:
            return ""

    def _out_loop(self) -> None:
        for ln in self.proc.stdout:
            self._lines.put(ln.rstrip("\n"))

    def connect(self) -> FirmwareInfo:
        self.start()
        return super().connect()

    def _kill(self) -> None:
        if self.proc is None:
            return
        try:
            if self.proc.poll() is None:
                try:
                    self.proc.stdin.write("quit\n")
                    self.proc.stdin.flush()
                    self.proc.stdin.close()
                except Exception:
                    pass
                try:
                    self.proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout=2.0)
        finally:
            self.proc = None
            self.clock.detach()
            if self._clock_file is not None:
                try:
                    os.unlink(self._clock_file)
                except OSError:
                    pass
                self._clock_file = None

    def close(self) -> None:
        super().close()
        self._kill()

    # ---- control channel ----------------------------------------------------------------
    def _ctl(self, cmd: str, expect: str, timeout: float = 2.0) -> str:
        proc = self.proc                    # (another thread may close the rig meanwhile)
        if proc is None or proc.poll() is not None:
            raise RigError(f"the emulator is not running ({self._stderr_text().strip()})")
        with self._ctl_lock:
            while True:  # drop stale lines (e.g. from 'stream')
                try:
                    self._lines.get_nowait()
                except queue.Empty:
                    break
            try:
                proc.stdin.write(cmd + "\n")
                proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError) as exc:      # ValueError: stdin closed by close()
                raise RigError(f"emulator control channel closed: {exc}")
            deadline = time.monotonic() + timeout
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RigError(f"emulator did not answer '{cmd}' within {timeout:.1f} s")
                try:
                    ln = self._lines.get(timeout=left)
                except queue.Empty:
                    continue
                if ln.startswith("ERR"):
                    raise RigError(f"emulator refused '{cmd}': {ln}")
                if ln.startswith(expect):
                    return ln

    def truth(self) -> dict[str, float | str]:
        """Ground truth of the plant: t (simulated s), psi, theta, phi, alpha, beta (deg),
        v_psi, v_theta (V), i_psi, i_theta (A), w_psi, w_theta (gimbal deg/s), duty_psi,
        duty_theta, enc_psi/theta/phi (counts on the pins), button, link, reachable, m_alpha, m_beta
        (the foot's passive moments, N m), load_psi, load_theta (their torque on the gimbals, N m),
        speed (x real time)."""
        ln = self._ctl("state", "STATE")
        out: dict[str, float | str] = {}
        for tok in ln.split()[1:]:
            k, _, v = tok.partition("=")
            try:
                out[k] = float(v)
            except ValueError:
                out[k] = v
        return out

    @staticmethod
    def _t_of(ln: str) -> float:
        for tok in ln.split():
            if tok.startswith("t="):
                return float(tok[2:])
        return float("nan")

    def set_button(self, open_: bool) -> float:
        """Patient stop button: ``True`` = open (pressed / wire broken) = stop. Returns the
        simulated time (s) at which it changed."""
        return self._t_of(self._ctl(f"button {'open' if open_ else 'closed'}", "OK"))

    def block(self, axis: str, on: bool = True) -> float:
        """Jam the ``psi`` or ``theta`` gimbal mechanically (stall test). Returns sim time."""
        return self._t_of(self._ctl(f"block {axis} {'on' if on else 'off'}", "OK"))

    def sense(self, axis: str, mode: str = "ok", gain: float = 1.0) -> float:
        """The current sense of the ``psi`` or ``theta`` motor: ``ok``, ``open`` (a broken wire:
        reads 0), ``short`` (full scale); ``gain`` != 1 a sense that reads that fraction (test
        hook, as :meth:`hil.sim_rig.SimRig.sense`). Returns sim time."""
        if axis not in ("psi", "theta") or mode not in ("ok", "open", "short"):
            raise RigError(f"sense: psi|theta ok|open|short, got {axis!r} {mode!r}")
        t = self._t_of(self._ctl(f"sense {axis} {mode}", "OK"))
        if gain != 1.0:
            t = self._t_of(self._ctl(f"sense {axis} gain {float(gain)!r}", "OK"))
        return t

    def load(self, axis: str, torque_nm: float) -> float:
        """A constant torque on the ``psi`` or ``theta`` gimbal (a known weight, N m; as
        :meth:`hil.sim_rig.SimRig.load`). Returns sim time."""
        return self._t_of(self._ctl(f"load {axis} {float(torque_nm)!r}", "OK"))

    def link(self, up: bool) -> float:
        """Cut (``False``) or restore the serial link in both directions. Returns sim time."""
        return self._t_of(self._ctl(f"link {'up' if up else 'down'}", "OK"))
