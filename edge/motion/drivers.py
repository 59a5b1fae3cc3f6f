"""Build the rig from config: the driver is picked by name from the registry
(`edge.motion.config.AXIS_DRIVERS`) and its module imported only when chosen.

``open_rig(cfg.motion, clock=..., gate=...)`` is the one call the station controller makes; a laptop
running ``driver = "sim"`` never imports gpiozero or pymodbus.  Hardware handles are injected where a
test (or the controller) already has them: ``pin_factory=`` for gpio-stepper (gpiozero's
MockFactory in tests) and ``registers=`` for plc-axis (any `RegisterAccess`); without them the
real ones are opened here and closed with the rig.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from edge.clock import Clock, MonotonicClock, VirtualClock
from edge.errors import ConfigError
from edge.motion.config import AXIS_DRIVERS, MotionSection
from edge.motion.registry import DriverParts
from edge.motion.rig import LiftAxis, RailAxis, Rig
from edge.typing import MotionGate, PinFactory

if TYPE_CHECKING:
    from edge.motion.driver import RegisterAccess


def clock_for(cfg: MotionSection) -> Clock:
    """The clock a station with this config should run on: virtual time only for a scaled sim."""
    if cfg.driver == "sim" and cfg.sim.time_scale != 1.0:
        return VirtualClock(time_scale=cfg.sim.time_scale)
    return MonotonicClock()


async def open_rig(
    cfg: MotionSection,
    *,
    clock: Clock,
    gate: MotionGate,
    pin_factory: PinFactory | None = None,
    registers: RegisterAccess | None = None,
) -> Rig:
    """Open the configured driver(s) and wrap them in axes that enforce the motion rules."""
    spec = AXIS_DRIVERS.get(cfg.driver)
    if spec is None:  # the config model already restricts the names; this guards direct callers
        raise ConfigError(f"motion.driver = {cfg.driver!r}: not one of {', '.join(AXIS_DRIVERS)}")
    parts = DriverParts(clock=clock, pin_factory=pin_factory, registers=registers)
    rail_driver, lift_driver = await spec.load_opener()(cfg, parts)
    rail = RailAxis("rail", rail_driver, cfg.rail.tuning(), clock=clock, gate=gate)
    lift = (
        None
        if lift_driver is None
        else LiftAxis("lift", lift_driver, cfg.lift.tuning(), clock=clock, gate=gate)
    )
    return Rig(rail, lift)
