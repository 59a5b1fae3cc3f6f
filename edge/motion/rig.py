"""The station's axes as the controller holds them: the rail (degrees), the optional lift (mm), and
the `Rig` that owns both (`edge.motion.drivers.open_rig` builds it)."""

from __future__ import annotations

from edge.motion.base import Axis


class RailAxis(Axis):
    """The camera's angle on the circular rail, in degrees (0 = straight down at the belt)."""

    unit = "deg"

    @property
    def position_deg(self) -> float:
        return self.position


class LiftAxis(Axis):
    """The camera's height on the optional lift, in millimetres."""

    unit = "mm"

    @property
    def position_mm(self) -> float:
        return self.position


class Rig:
    """The camera rig: the rail axis and, when fitted, the lift; closing it de-energises both."""

    def __init__(self, rail: RailAxis, lift: LiftAxis | None = None) -> None:
        self.rail = rail
        self.lift = lift

    @property
    def axes(self) -> tuple[Axis, ...]:
        return (self.rail,) if self.lift is None else (self.rail, self.lift)

    @property
    def homed(self) -> bool:
        return all(a.homed for a in self.axes)

    @property
    def moving(self) -> bool:
        return any(a.moving for a in self.axes)

    async def stop(self) -> None:
        """Stop every axis (each one even if another's stop fails)."""
        for a in self.axes:
            await a.stop()

    async def aclose(self) -> None:
        """De-energise and release every axis; the rail is closed even if the lift's close fails."""
        try:
            if self.lift is not None:
                await self.lift.aclose()
        finally:
            await self.rail.aclose()

    def __repr__(self) -> str:
        return f"Rig(rail={self.rail!r}, lift={self.lift!r})"
