"""The rig firmware's fault flags: bit values (part of the wire protocol, see hil/PROTOCOL.md) and names.

Latched by the firmware, reported in every telemetry frame and written into the run log's ``fault``
column; the run-log reader and the report name them with :func:`fault_names`.
"""
from __future__ import annotations



FAULT_WATCHDOG = 0x0001      #: no valid frame from the host for 200 ms
FAULT_ESTOP = 0x0002         #: ESTOP command received
FAULT_STOP_BUTTON = 0x0004   #: patient stop button pressed (input open)
FAULT_STALL_PSI = 0x0008     #: outer gimbal driven hard without encoder motion
FAULT_STALL_THETA = 0x0010   #: inner gimbal driven hard without encoder motion
FAULT_LIMIT_PSI = 0x0020     #: outer gimbal measured beyond its hard position limit
FAULT_LIMIT_THETA = 0x0040   #: inner gimbal measured beyond its hard position limit
FAULT_ENCODER = 0x0080       #: impossible quadrature transition seen (lost edges / noise)
FAULT_BOUNDS_PSI = 0x0100    #: outer gimbal measured outside this session's bounds (SET_BOUNDS)
FAULT_BOUNDS_THETA = 0x0200  #: inner gimbal measured outside this session's bounds
FAULT_OVERLOAD_PSI = 0x0400  #: outer gimbal's motor held at its current limit: backed off, then latched
FAULT_OVERLOAD_THETA = 0x0800  #: inner gimbal's motor held at its current limit: backed off, then latched
FAULT_SENSE_PSI = 0x1000     #: outer motor's current sense saturated, read nothing while driving, or a current while off
FAULT_SENSE_THETA = 0x2000   #: the same for the inner motor

FAULT_NAMES: dict[int, str] = {
    FAULT_WATCHDOG: "watchdog",
    FAULT_ESTOP: "estop",
    FAULT_STOP_BUTTON: "stop_button",
    FAULT_STALL_PSI: "stall_psi",
    FAULT_STALL_THETA: "stall_theta",
    FAULT_LIMIT_PSI: "limit_psi",
    FAULT_LIMIT_THETA: "limit_theta",
    FAULT_ENCODER: "encoder",
    FAULT_BOUNDS_PSI: "bounds_psi",
    FAULT_BOUNDS_THETA: "bounds_theta",
    FAULT_OVERLOAD_PSI: "overload_psi",
    FAULT_OVERLOAD_THETA: "overload_theta",
    FAULT_SENSE_PSI: "sense_psi",
    FAULT_SENSE_THETA: "sense_theta",
}


def fault_names(flags: int) -> tuple[str, ...]:
    """Names of the fault bits set in ``flags`` (unknown bits appear as ``bit<N>``)."""
    out = []
    for bit in range(16):
        v = 1 << bit
        if flags & v:
            out.append(FAULT_NAMES.get(v, f"bit{bit}"))
    return tuple(out)
