"""The Protocols and type aliases several rooms share, in one module (as structlog's ``typing.py``).

Everything here is an interface with no behaviour, so any room may import it without pulling in
another room: `edge.safety` implements `MotionGate` and watches a `GuardedRig` without importing
`edge.motion`; the motion, safety and fieldbus GPIO users all take a `PinFactory` and `PinName`s.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from edge.faults import FaultCode
from edge.packml import MoveKind

__all__ = ["AxisFaultInfo", "GuardedAxis", "GuardedRig", "MotionGate", "PinFactory", "PinName"]

PinName = int | str
"""A pin as gpiozero accepts it: 17, "GPIO17", "BCM17", "BOARD11", "J8:11"."""


class PinFactory(Protocol):
    """A gpiozero pin factory (``MockFactory``, ``LGPIOFactory``): devices take it as ``pin_factory=``."""

    def pin(self, name: PinName) -> Any:
        """The pin called ``name`` (gpiozero's own ``Pin``; tests drive a mock one)."""
        ...

    def close(self) -> None:
        """Release every pin the factory opened."""
        ...


class MotionGate(Protocol):
    """The interlocks as the axis sees them (implemented by `edge.safety.SafetySupervisor`)."""

    def require_start(self, axis: str, kind: MoveKind) -> None:
        """Raise `MotionRefused` unless this motion may start now."""
        ...

    def require_continue(self, axis: str, kind: MoveKind) -> None:
        """Raise `MotionRefused` (and latch a fault) if a permissive dropped during this motion."""
        ...


class AxisFaultInfo(Protocol):
    """An axis's latched fault as the supervisor reads it."""

    @property
    def code(self) -> FaultCode: ...

    @property
    def cause(self) -> str: ...


class GuardedAxis(Protocol):
    """What the safety supervisor needs of one axis: is it moving, its fault, and a way to stop it."""

    @property
    def name(self) -> str: ...

    @property
    def moving(self) -> bool: ...

    @property
    def fault(self) -> AxisFaultInfo | None: ...

    async def trip(self, code: FaultCode, cause: str) -> None:
        """Stop at once and de-energise because an interlock dropped."""
        ...

    async def clear_fault(self) -> None:
        """Clear the latched axis fault (part of the explicit reset); never moves."""
        ...


class GuardedRig(Protocol):
    """The rig as the safety supervisor watches it (implemented by `edge.motion.rig.Rig`)."""

    @property
    def axes(self) -> Sequence[GuardedAxis]: ...

    @property
    def homed(self) -> bool: ...
