"""Motion errors, free of I/O.  `MotionError` and `MotionRefused` live in `edge.errors` (the
interlocks in `edge.safety` raise them too, without importing motion); they are named here as well
because they are part of motion's error family."""

from __future__ import annotations

from edge.errors import EdgeError, MotionError, MotionRefused
from edge.faults import FaultCode

__all__ = ["AxisFault", "DriveError", "MotionError", "MotionRefused", "MotionStopped", "MoveRejected"]


class AxisFault(MotionError):
    """The axis failed (stall, timeout, lost home, limit switch, drive fault); latched."""

    def __init__(self, axis: str, code: FaultCode, cause: str) -> None:
        super().__init__(f"{axis} axis fault {int(code)} ({code.name}): {cause}")
        self.axis = axis
        self.code = code
        self.cause = cause


class MotionStopped(MotionError):
    """A move ended early: stop() was called or an interlock tripped."""


class MoveRejected(EdgeError, ValueError):
    """A motion command is invalid as given (bad number, outside the soft limits, not homed, busy)."""


class DriveError(EdgeError, RuntimeError):
    """A driver could not talk to its hardware; the axis turns this into an AXIS_COMMS fault."""
