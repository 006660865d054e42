"""Errors that the command line turns into exit codes.

The command line promises (docs/formats.md): exit 2 for bad input with one line naming the file and
the row, column or field at fault; exit 3 when a solver or the rig failed; 130 when interrupted.
Library code raises these instead of printing, so the API stays usable from Python.
"""
from __future__ import annotations

import math


class AnkleOcpError(Exception):
    """Base class: carries the exit code the command line should use."""

    exit_code = 1


class BadInput(AnkleOcpError):
    """The user gave something we cannot use (exit code 2).

    The message must name the file and the row/column/field, and say what was expected.
    """

    exit_code = 2

    def __init__(self, message: str, *, file: str | None = None, where: str | None = None):
        parts = []
        if file:
            parts.append(str(file))
        if where:
            parts.append(str(where))
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class SolverFailure(AnkleOcpError):
    """A solver, an identifiability check or the rig failed (exit code 3). Say what was tried."""

    exit_code = 3


class Degenerate(SolverFailure):
    """The data cannot determine what was asked (missing excitation); exit code 3."""


class RecordingFailed(SolverFailure):
    """A recorded file (session, run log) could not be written, e.g. the disk is full (exit code 3).

    The rows written before the failure are kept, whole; the motion is stopped softly."""


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP while the rig moves (:func:`hil.faultstop.stop_signals`): handled like
    Ctrl-C (soft stop, rows kept), then exit 143 for SIGTERM, 3 for SIGHUP."""

    def __init__(self, signum: int, name: str):
        super().__init__(f"terminated by {name}")
        self.signum = signum
        self.name = name
        self.exit_code = 143 if name == "SIGTERM" else 3


class Implausible(SolverFailure):
    """The data parse but cannot be right (encoder counts for degrees, swapped columns): exit code 3,
    naming the likely cause."""


def shown(value) -> str:
    """A value read from a JSON or TOML file, as a message quotes it back: as the file spells it
    (null, true, false, numbers, quoted text, lists) and a non-finite number in words, never a
    Python repr (None, True, nan)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "not-a-number"
        return ("infinity" if value > 0 else "minus infinity") if math.isinf(value) else f"{value:g}"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(shown(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {shown(v)}" for k, v in value.items()) + "}"
    return f"a {type(value).__name__}"
