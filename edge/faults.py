"""Fault codes: why motion was stopped or refused, in words and in the number the PLC and SCADA read.

Shared by the interlocks (`edge.safety`), the axes (`edge.motion`) and, later, the fieldbus that
publishes the latched fault, so a code means the same thing everywhere.  1xx: a permissive dropped
(or the supervisor failed); 2xx: the axis itself failed; 3xx: the station's own storage.
"""

from __future__ import annotations

from enum import IntEnum


class FaultCode(IntEnum):
    """A latched fault's code (register value = enum value)."""

    NONE = 0
    ESTOP_CHAIN_OPEN = 101
    GUARD_OPEN = 102
    CONVEYOR_RUNNING = 103
    RIG_NOT_HOMED = 104
    PLC_HEARTBEAT_STALE = 105
    SUPERVISOR_FAILED = 106
    AXIS_STALL = 201
    AXIS_MOVE_TIMEOUT = 202
    AXIS_LOST_HOME = 203
    AXIS_LIMIT_SWITCH = 204
    AXIS_HOMING_FAILED = 205
    AXIS_DRIVE_FAULT = 206
    AXIS_COMMS = 207
    STATE_DIR_FULL = 301

    @property
    def text(self) -> str:
        """A one-line description for people (CLI, HMI, logs)."""
        return _TEXT[self]


_TEXT: dict[FaultCode, str] = {
    FaultCode.NONE: "no fault",
    FaultCode.ESTOP_CHAIN_OPEN: "the e-stop chain is open",
    FaultCode.GUARD_OPEN: "the guard is open",
    FaultCode.CONVEYOR_RUNNING: "the conveyor is running",
    FaultCode.RIG_NOT_HOMED: "the rig is not homed",
    FaultCode.PLC_HEARTBEAT_STALE: "the PLC heartbeat is stale",
    FaultCode.SUPERVISOR_FAILED: "the interlock supervisor itself failed",
    FaultCode.AXIS_STALL: "the axis stalled: its position stopped progressing",
    FaultCode.AXIS_MOVE_TIMEOUT: "the move took longer than its time limit",
    FaultCode.AXIS_LOST_HOME: "the axis lost its home reference",
    FaultCode.AXIS_LIMIT_SWITCH: "a hardware limit switch was hit",
    FaultCode.AXIS_HOMING_FAILED: "the homing sequence did not find the home switch",
    FaultCode.AXIS_DRIVE_FAULT: "the drive reported a fault",
    FaultCode.AXIS_COMMS: "the drive could not be reached",
    FaultCode.STATE_DIR_FULL: "the state directory's disk is below [journal] min_free_mb: no bag is taken",
}
