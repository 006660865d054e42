"""Hardware in the loop: drive a rig (a stage: imports the shared domain, and identification's and
trajectories' public API, never the reverse).

Public API (import from the modules; ``hil.acquire`` is also the name of a function):

* :func:`hil.rig.open_rig` — the one factory for ``--rig sim|emulator|PORT``; every back-end
  (:class:`hil.sim_rig.SimRig`, :class:`hil.emulator_rig.EmulatorRig`,
  :class:`hil.serial_rig.SerialRig`) implements :class:`hil.base.Rig` and imports only ``hil.base``
  (the twin also its parts in :mod:`hil.twin`: firmware, plant, clock).
* :mod:`hil.stream` — the one streaming loop every motion drives (:class:`~hil.stream.StreamInput`,
  :class:`~hil.stream.StreamOutput`, one :meth:`~hil.stream.Stream.update` per control tick);
  :mod:`hil.faultstop` — the one stop path (soft stop, then slowly back to neutral).
* :func:`hil.executor.run_plan` — stream a plan with watchdogs, the envelope and a soft stop;
  :func:`hil.acquire.acquire` — a stop-and-go identification session;
  :func:`hil.continuous.acquire_continuous` — a continuous sweep.
* :mod:`hil.protocol` — the wire protocol shared with the firmware (PROTOCOL.md).
"""
