"""Errors that the command line turns into exit codes.

The command line promises (interfaces.md): exit 2 for bad input with one line naming the file and
the row, column or field at fault; exit 3 when a solver or the rig failed; 130 when interrupted.
Library code raises these instead of printing, so the API stays usable from Python.
"""
from __future__ import annotations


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
