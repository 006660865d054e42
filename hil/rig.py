"""The one rig factory: :func:`open_rig` turns a ``--rig`` value into a (not yet connected) back-end.

The back-ends (:mod:`hil.sim_rig`, :mod:`hil.emulator_rig`, :mod:`hil.serial_rig`) import only the
interface in :mod:`hil.base`; this module imports them, so nothing imports back. Used by the
``run``/``acquire`` commands and the demo workflow alike.
"""
from __future__ import annotations

from typing import Sequence

from ankle_ocp.model import rig_axes
from hil.base import Rig
from hil.emulator_rig import EmulatorRig
from hil.serial_rig import SerialRig
from hil.sim_rig import SimRig

SIM_SPECS = ("sim", "emulator")


def open_rig(spec: str, sim_axes: Sequence[float] | None = None, *, side: str | None = None, **kwargs) -> Rig:
    """Make (not yet connected) a rig from a ``--rig`` value: ``sim``, ``emulator`` or a serial
    port path (``/dev/ttyACM0``, ``COM3``). ``sim_axes`` = (θz, θy, φz, φy) in degrees for the
    simulated patient (sim and emulator only), in the rig frame, or with ``side`` the anatomical
    axes of that foot (the twin mirrors a left foot itself; the emulator is given the rig frame).
    Extra keyword arguments go to the back-end."""
    if spec == "sim":
        if side is not None:
            kwargs["side"] = side
        return SimRig(sim_axes=sim_axes, **kwargs)
    if spec == "emulator":
        if side is not None:
            kwargs["side"] = side
            if sim_axes is not None:
                sim_axes = rig_axes(tuple(sim_axes), side)
        return EmulatorRig(sim_axes=sim_axes, **kwargs)
    return SerialRig(spec, **kwargs)
