"""What the stages of the pipeline share: how a front end follows and stops a stage
(:class:`Controls`), how a stage ended (:class:`Outcome`), and the rig it drives (:class:`RigSpec`,
opened by :func:`connected`)."""
from __future__ import annotations

import contextlib
import math
import threading
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Callable, Iterator

from ankle_ocp.app.cliutil import check_port
from ankle_ocp.consistency import ModelConsistency
from ankle_ocp.errors import BadInput
from ankle_ocp.limits import RigLimits
from ankle_ocp.model import PatientModel
from ankle_ocp.rom import Rom
from hil import rig as rigs
from hil.base import FirmwareInfo, Rig
from hil.homing import ZeroStore, zero_checked
from hil.stream import Controls as StreamControls, OperatorStop, TickRow


class Outcome(str, Enum):
    """How a stage ended (a result's ``outcome``)."""

    COMPLETED = "completed"
    STOPPED = "stopped"                      #: a check, a fault or the rig stopped the motion (soft stop done)
    OPERATOR = "stopped by operator"         #: the front end's stop request (soft stop done)
    INTERRUPTED = "interrupted"              #: Ctrl-C or a signal (a session names the stage)
    REFUSED = "refused"                      #: bad input, a design or fit refused: nothing moved


@dataclass(frozen=True)
class Controls:
    """How a front end follows and stops a stage, instead of printing.

    ``stop`` and ``observer`` reach the rig's streaming loop (:class:`hil.stream.Controls`: the stop
    is answered at the next control tick as Ctrl-C is, the observer is called in the loop thread
    with each tick's :class:`~hil.stream.TickRow` and must return at once); ``progress(done, total)``
    (samples, or seconds of a plan or sweep), ``step(text)`` (the current step of a design),
    ``echo(line)`` (what a stage has to say), ``warn(line)`` (a warning, as soon as it is known);
    ``result(r)``: a session calls it with each finished stage's result."""

    stop: threading.Event | None = None
    observer: Callable[[TickRow], None] | None = None
    progress: Callable[[float, float], None] | None = None
    step: Callable[[str], None] | None = None
    echo: Callable[[str], None] | None = None
    warn: Callable[[str], None] | None = None
    result: Callable[[Any], None] | None = None

    @property
    def stream(self) -> StreamControls:
        return StreamControls(self.stop, self.observer)

    def say(self, line: str) -> None:
        if self.echo is not None:
            self.echo(line)

    def warning(self, line: str) -> None:
        if self.warn is not None:
            self.warn(line)

    def check_stop(self) -> None:
        """Between stages: the stop request, answered before anything more moves."""
        if self.stop is not None and self.stop.is_set():
            raise OperatorStop


QUIET = Controls()


def fmt_axes(axes) -> str:
    return ",".join(f"{a:g}" for a in axes)


@dataclass(frozen=True)
class RigSpec:
    """The rig a stage drives: ``backend`` ``sim`` (the in-process twin), ``emulator`` (the real
    firmware under simavr) or a serial port; for the twin and the emulator the hidden foot
    (``sim_axes``, the anatomical axes of the ``side`` foot; its ``sim_rom``, ``backlash_deg``) and,
    for the twin, simulated time (``sim_fast``), the platform encoder's lag and the unit-to-unit
    spread (``sim_seed``: the worm gears' friction drawn from it). ``config``: RIG.toml (the gimbal
    limits; None: built-in). The host's zero records live in ``state_dir`` (one per ``rig_id``);
    ``home_first(text) -> bool`` is the operator's confirmation of neutral when the rig is to be
    homed in the stage's own connection (each twin or emulator is a new board)."""

    backend: str = "sim"
    sim_axes: tuple[float, float, float, float] | None = None
    side: str | None = None
    backlash_deg: float = 0.0
    sim_fast: bool = False
    sim_platform_lag_ms: float = 0.0
    sim_rom: Rom | None = None
    sim_seed: int | None = None
    config: str | None = None
    state_dir: str | None = None
    rig_id: str | None = None
    home_first: Callable[[str], bool] | None = None

    @property
    def simulated(self) -> bool:
        return self.backend in rigs.SIM_SPECS

    def check(self) -> None:
        """Refuse (BadInput naming the option) what does not apply to this back-end."""
        if self.simulated:
            if self.backend != "sim":
                for opt, given, why in (("--sim-fast", self.sim_fast, "the emulator runs in real time"),
                                        ("--sim-platform-lag-ms", self.sim_platform_lag_ms > 0,
                                         "the emulator's firmware latches all three encoders together"),
                                        ("--sim-seed", self.sim_seed is not None,
                                         "the emulator's plant has no unit-to-unit spread")):
                    if given:
                        raise BadInput(f"{opt} applies to --rig sim only ({why})", where=opt)
            return
        if not self.backend.strip():
            raise BadInput("expected sim, emulator or a serial port", where="--rig")
        for opt, given in (("--sim-axes", self.sim_axes is not None), ("--backlash-deg", self.backlash_deg > 0),
                           ("--sim-fast", self.sim_fast), ("--sim-platform-lag-ms", self.sim_platform_lag_ms > 0),
                           ("--sim-rom", self.sim_rom is not None), ("--sim-seed", self.sim_seed is not None)):
            if given:
                raise BadInput(f"{opt} applies to --rig sim or emulator only, not to a serial port", where=opt)
        check_port(self.backend)

    def limits(self) -> RigLimits:
        return RigLimits.load(self.config)

    def id(self) -> str:
        """``rig_id``, else what the rig is called once connected: sim, emulator or serial:PORT."""
        return self.rig_id or (self.backend if self.simulated else f"serial:{self.backend}")

    def sim_comment(self, sep: str = ": ") -> str | None:
        """The session / run-log comment saying which simulated patient was on the rig."""
        if not self.simulated:
            return None
        return (f"sim_axes{sep}{fmt_axes(self.sim_axes) if self.sim_axes else 'default'}; backlash "
                f"{self.backlash_deg:g} deg" + (f"; platform lag {self.sim_platform_lag_ms:g} ms"
                                                if self.sim_platform_lag_ms else "")
                + (f"; foot ROM {self.sim_rom.text()} deg (DF,PF,INV,EV)" if self.sim_rom else "")
                + (f"; sim_seed {self.sim_seed}" if self.sim_seed is not None else ""))

    def open(self) -> Rig:
        """The (not yet connected) rig, through the one factory :func:`hil.rig.open_rig`."""
        self.check()
        kw: dict = {}
        if self.simulated:
            kw["backlash_deg"] = self.backlash_deg
            if self.side is not None:                 # sim_axes are then that foot's anatomical axes
                kw["side"] = self.side
            if self.sim_rom is not None:
                kw["foot_rom"] = self.sim_rom
            if self.backend == "sim":
                kw["realtime"] = not self.sim_fast
                if self.sim_platform_lag_ms > 0:
                    kw["platform_lag_s"] = self.sim_platform_lag_ms / 1000.0
                if self.sim_seed is not None:
                    kw["seed"] = self.sim_seed
        axes = self.sim_axes if self.simulated else None
        return rigs.open_rig(self.backend, axes, **kw)

    def homing(self) -> dict:
        """:func:`hil.homing.zero_checked`'s options. Every sim or emulator is a new simulated board
        made at its true neutral: it has no past pose (forget) and is homed in its own connection."""
        if self.simulated:
            return {"home_first": self.home_first, "forget": True,
                    "hint": f"add --home (each --rig {self.backend} is a new simulated board, homed in its own "
                            "connection)"}
        return {"home_first": self.home_first, "hint": f"run `ankle-ocp home --rig {self.backend}` first",
                "home_hint": f"ankle-ocp home --rig {self.backend}"}


def check_current_limit(value: float | None) -> None:
    """Refuse (BadInput naming --current-limit-a) a limit that is not positive or above the ceiling."""
    if value is None:
        return
    ceiling = FirmwareInfo(0, "").current_ceiling_a
    if not (math.isfinite(value) and value > 0):
        raise BadInput(f"expected a positive current in amperes, got {value:g}", where="--current-limit-a")
    if value > ceiling:
        raise BadInput(f"{value:g} A is above the firmware's ceiling of {ceiling:g} A (CURRENT_CEILING_MA in "
                       "hil/firmware/ankle_rig/config.h)", where="--current-limit-a")


def consistency_for(model: PatientModel | None, source: str | Path | None) -> ModelConsistency | None:
    """The host's check that the foot moves as ``model`` (loaded from ``source``) predicts, its
    tolerance the model's own 95 % cones: the one check a run and an acquisition with a model make."""
    if model is None:
        return None
    return ModelConsistency(model, Path(source).name if source is not None else "the model")


@contextlib.contextmanager
def connected(spec: RigSpec, by: str, echo: Callable[[str], None] | None = None,
              rig: Rig | None = None) -> Iterator[Rig]:
    """The rig of ``spec`` (or ``rig``, made by the caller), homed first when ``spec.home_first``
    is given, its zero checked before anything moves and its last pose recorded after, however the
    motion ends; closed on the way out."""
    rig = rig if rig is not None else spec.open()
    with zero_checked(rig, ZeroStore(spec.state_dir), spec.id(), by, echo=echo, **spec.homing()):
        yield rig


def written(paths) -> tuple[Path, ...]:
    """The paths among ``paths`` that exist (the files a stage wrote)."""
    return tuple(Path(p) for p in paths if p is not None and Path(p).exists())
