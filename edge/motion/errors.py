"""Motion errors, kept free of I/O so the pure interlock logic can raise them too."""

from __future__ import annotations

from edge.errors import EdgeError
from edge.faults import FaultCode


class MotionError(EdgeError, RuntimeError):
    """Base of motion failures that happen at run time."""


class AxisFault(MotionError):
    """The axis failed (stall, timeout, lost home, limit switch, drive fault); latched."""

    def __init__(self, axis: str, code: FaultCode, cause: str) -> None:
        super().__init__(f"{axis} axis fault {int(code)} ({code.name}): {cause}")
        self.axis = axis
        self.code = code
        self.cause = cause


class MotionRefused(MotionError):
    """The motion gate (the interlocks) refused or ended a motion."""

    def __init__(self, message: str, code: FaultCode, cause: str) -> None:
        super().__init__(message)
        self.code = code
        self.cause = cause


class MotionStopped(MotionError):
    """A move ended early: stop() was called or an interlock tripped."""


class MoveRejected(EdgeError, ValueError):
    """A motion command is invalid as given (bad number, outside the soft limits, not homed, busy)."""


class DriveError(EdgeError, RuntimeError):
    """A driver could not talk to its hardware; the axis turns this into an AXIS_COMMS fault."""
