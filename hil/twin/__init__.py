"""The digital twin's parts, composed by :class:`hil.sim_rig.SimRig` behind the :class:`hil.base.Rig` interface.

* :mod:`hil.twin.firmware` -- the firmware's 1 kHz loop and protocol-2 state machine with its
  integer semantics (a mirror of hil/firmware/ankle_rig: command limiter, bounds, faults, sessions);
* :mod:`hil.twin.plant` -- what the firmware drives and reads: two DC motors behind self-locking
  worm gears (with backlash), three encoders, and the hidden patient's foot on the closed chain;
* :mod:`hil.twin.clock` -- simulated time at the control rate, events scheduled on it, and the
  driver that runs it against the wall clock (``realtime=True``).
"""
