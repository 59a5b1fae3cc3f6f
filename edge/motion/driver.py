"""What a motion back-end implements (`AxisDriver`) and reports (`DriveStatus`), and an axis's tuning.

Drivers (``sim``, ``gpio-stepper``, ``plc-axis``) start a move, halt, read the drive's status,
energise and de-energise; they know nothing about soft limits, timeouts, stalls, settling or
interlocks, which `edge.motion.base.Axis` holds once for all of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

from edge.motion.profile import move_time_s


class RegisterAccess(Protocol):
    """Holding-register access to one Modbus device; errors are raised as `DriveError`."""

    async def read_holding(self, address: int, count: int) -> list[int]: ...

    async def write_holding(self, address: int, values: Sequence[int]) -> None: ...

    async def aclose(self) -> None: ...


class AxisState(Enum):
    """What the axis is doing, as the controller and SCADA see it."""

    IDLE = "idle"  # at rest, not (yet) at a commanded target
    MOVING = "moving"  # moving, homing or settling
    IN_POSITION = "in_position"  # at the last target and settled: a capture may start
    FAULT = "fault"  # a latched fault; de-energised until clear_fault()


@dataclass(frozen=True)
class DriveStatus:
    """One reading of a drive, in the axis's units."""

    position: float
    moving: bool  # the drive is still executing its last move
    homed: bool  # the drive's position reference is valid
    home_switch: bool | None = None  # None: the edge cannot read a home switch (the PLC homes)
    limit_switch: bool = False  # a hardware end-of-travel switch is active
    fault: str | None = None  # a fault the drive itself reports


class AxisDriver(Protocol):
    """What a motion back-end implements; positions and speeds in the axis's units."""

    native_homing: bool
    """True when the drive runs its own homing (`begin_home`); else the axis searches the switch."""

    async def enable(self) -> None:
        """Energise the motor."""
        ...

    async def disable(self) -> None:
        """De-energise the motor; must not depend on anything else succeeding."""
        ...

    async def begin_move(self, target: float, speed: float, accel: float) -> None:
        """Start a rest-to-rest move and return at once."""
        ...

    async def begin_home(self, speed: float) -> None:
        """Start the drive's own homing sequence (only when ``native_homing``)."""
        ...

    async def halt(self) -> None:
        """Brake to rest as fast as the drive allows."""
        ...

    async def set_position(self, position: float) -> None:
        """Declare the current position (after the home switch was found) and mark the drive homed."""
        ...

    async def clear_fault(self) -> None:
        """Clear the drive's own fault memory (part of the explicit reset); never moves."""
        ...

    async def read_status(self) -> DriveStatus:
        """Read position, motion and switch state."""
        ...

    async def aclose(self) -> None:
        """De-energise the motor, then release the hardware; always de-energises."""
        ...


@dataclass(frozen=True)
class AxisTuning:
    """An axis's motion parameters in its own units (degrees or millimetres); built from config."""

    speed: float
    accel: float
    soft_min: float
    soft_max: float
    in_position_tol: float
    settle_s: float
    timeout_factor: float
    timeout_margin_s: float
    stall_window_s: float
    stall_min_progress: float
    poll_s: float
    home_switch_at: float  # where the home switch is, in axis coordinates
    home_direction: int  # -1 or +1: the way to travel to find the switch
    homing_speed: float
    homing_search: float  # the farthest the search may travel before homing fails
    home_backoff: float
    home_window: float  # the switch active farther than this past its edge means lost home
    park_at: float  # where homing leaves the axis

    def __post_init__(self) -> None:
        if not self.soft_min < self.soft_max:
            raise ValueError(f"soft limits {self.soft_min}..{self.soft_max} are empty")
        if not self.soft_min <= self.park_at <= self.soft_max:
            raise ValueError(f"park position {self.park_at} is outside the soft limits")
        if self.home_direction not in (-1, 1):
            raise ValueError(f"home direction must be -1 or +1, not {self.home_direction}")

    def move_timeout_s(self, distance: float, speed: float | None = None) -> float:
        """The time limit for a move: profile time × factor + margin."""
        t = move_time_s(distance, speed or self.speed, self.accel)
        return t * self.timeout_factor + self.timeout_margin_s
