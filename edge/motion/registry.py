"""The axis drivers by name: what ``[motion] driver`` may say, which sub-table each reads, how it opens.

One `AxisDriverSpec` per driver, listed in `edge.motion.config.AXIS_DRIVERS` next to the sections
they read; config validation (the driver names, which axes a driver can move, the Pi pins it claims)
and `edge.motion.drivers.open_rig` both read that table, so adding a driver is its module plus one
entry (and its sub-table on `MotionSection`).  The opener is named as ``"module:function"`` and
imported only when chosen, so a laptop running ``driver = "sim"`` never imports gpiozero or pymodbus.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from edge.clock import Clock
from edge.config_base import Section
from edge.registry import by_name, load
from edge.typing import PinFactory

if TYPE_CHECKING:
    from edge.motion.driver import AxisDriver, RegisterAccess


@dataclass(frozen=True)
class DriverParts:
    """What an opener gets besides the config: the clock, and hardware handles a test or the
    controller already holds (None: the opener opens the real ones and the driver closes them)."""

    clock: Clock
    pin_factory: PinFactory | None = None
    registers: RegisterAccess | None = None


class AxisDriverOpener(Protocol):
    """Open the rail's driver and, when ``[motion.lift]`` is enabled, the lift's."""

    async def __call__(self, cfg: Any, parts: DriverParts) -> tuple[AxisDriver, AxisDriver | None]:
        """``cfg`` is the ``[motion]`` section (`edge.motion.config.MotionSection`, which imports this
        module: it is not imported back)."""
        ...


@dataclass(frozen=True)
class AxisDriverSpec:
    """One axis driver: its config name, the sub-table it reads, and its opener."""

    name: str
    """What ``[motion] driver`` says."""
    section_type: type[Section]
    """The type of its sub-table ..."""
    section: str
    """... and that sub-table's key under ``[motion]`` (a `MotionSection` field)."""
    opener: str
    """``"module:function"`` of its `AxisDriverOpener`, imported only when the driver is chosen."""
    drives_lift: bool
    """Whether it can move the optional lift as well as the rail."""
    simulated: bool = False
    """A simulation (not offered as the hardware alternative in error messages)."""
    pin_fields: tuple[str, ...] = ()
    """The fields of its sub-table that name Pi pins (claimed for the one-owner-per-pin rule)."""

    def load_opener(self) -> AxisDriverOpener:
        opener: AxisDriverOpener = load(self.opener)
        return opener


def driver_table(*specs: AxisDriverSpec) -> dict[str, AxisDriverSpec]:
    """The registry, keyed by name; a name given twice is a programming error."""
    return by_name(*specs, what="axis driver")
