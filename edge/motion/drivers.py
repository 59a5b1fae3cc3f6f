"""Build the rig from config: the driver is picked by name and imported only when chosen.

``open_rig(cfg.motion, clock=..., gate=...)`` is the one call the station controller makes; a laptop
running ``driver = "sim"`` never imports gpiozero or pymodbus.  Hardware handles are injected where a
test (or the controller) already has them: ``pin_factory=`` for gpio-stepper (gpiozero's
MockFactory in tests) and ``registers=`` for plc-axis (any `RegisterAccess`); without them the
real ones are opened here and closed with the rig.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from edge.clock import Clock, MonotonicClock, VirtualClock
from edge.errors import ConfigError
from edge.motion.base import AxisDriver, LiftAxis, MotionGate, RailAxis, Rig
from edge.motion.config import MotionSection

if TYPE_CHECKING:
    from edge.motion.plc_axis import RegisterAccess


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
    pin_factory: Any = None,
    registers: RegisterAccess | None = None,
) -> Rig:
    """Open the configured driver(s) and wrap them in axes that enforce the motion rules."""
    rail_driver: AxisDriver
    lift_driver: AxisDriver | None = None
    if cfg.driver == "sim":
        from edge.motion.sim import SimAxisDriver

        s = cfg.sim
        rail_driver = SimAxisDriver(
            "rail",
            clock=clock,
            home_switch_at=cfg.rail.home_switch_deg,
            home_direction=cfg.rail.home_direction,
            limit_min_at=min(cfg.rail.soft_min_deg, cfg.rail.home_switch_deg) - s.limit_margin_deg,
            limit_max_at=cfg.rail.soft_max_deg + s.limit_margin_deg,
            start_position=s.start_deg,
            position_noise=s.position_noise_deg,
            overshoot=s.overshoot_deg,
            ring_time_constant_s=s.ring_time_constant_s,
            seed=s.seed,
        )
        if cfg.lift.enabled:
            lift_driver = SimAxisDriver(
                "lift",
                clock=clock,
                home_switch_at=cfg.lift.home_switch_mm,
                home_direction=cfg.lift.home_direction,
                limit_min_at=min(cfg.lift.soft_min_mm, cfg.lift.home_switch_mm) - s.lift_limit_margin_mm,
                limit_max_at=cfg.lift.soft_max_mm + s.lift_limit_margin_mm,
                start_position=s.lift_start_mm,
                position_noise=s.lift_position_noise_mm,
                overshoot=s.lift_overshoot_mm,
                ring_time_constant_s=s.ring_time_constant_s,
                seed=s.seed + 1,
            )
    elif cfg.driver == "gpio-stepper":
        from edge.motion.gpio_stepper import GpioStepperDriver

        if pin_factory is None:
            pin_factory = _default_pin_factory()
        rail_driver = GpioStepperDriver(cfg.gpio_stepper, cfg.rail, clock=clock, pin_factory=pin_factory)
    elif cfg.driver == "plc-axis":
        from edge.motion.plc_axis import PlcAxisDriver, open_modbus_registers

        p = cfg.plc_axis
        owns = registers is None
        regs: RegisterAccess = await open_modbus_registers(p) if registers is None else registers
        try:
            rail_driver = PlcAxisDriver(
                "rail",
                regs,
                clock=clock,
                base_register=p.rail_base_register,
                counts_per_unit=p.rail_counts_per_deg,
                span=(cfg.rail.soft_min_deg, cfg.rail.soft_max_deg),
                owns=owns,
            )
            if cfg.lift.enabled:
                lift_driver = PlcAxisDriver(
                    "lift",
                    regs,
                    clock=clock,
                    base_register=p.lift_base_register,
                    counts_per_unit=p.lift_counts_per_mm,
                    span=(cfg.lift.soft_min_mm, cfg.lift.soft_max_mm),
                    owns=False,
                )
        except ConfigError:
            if owns:
                await regs.aclose()
            raise
    else:  # the config model already restricts the names; this guards direct callers
        raise ConfigError(f"motion.driver = {cfg.driver!r}: not one of sim, gpio-stepper, plc-axis")
    rail = RailAxis("rail", rail_driver, cfg.rail.tuning(), clock=clock, gate=gate)
    lift = (
        None
        if lift_driver is None
        else LiftAxis("lift", lift_driver, cfg.lift.tuning(), clock=clock, gate=gate)
    )
    return Rig(rail, lift)


def _default_pin_factory() -> Any:
    """gpiozero's lgpio back-end, the one a Raspberry Pi 4/5 uses."""
    from edge.gpio.base import GpioError
    from edge.gpio.factory import make_pin_factory

    try:
        return make_pin_factory("lgpio")
    except GpioError as exc:  # no lgpio, or an lgpio error off a Pi: name the library's own words
        cause = exc.__cause__ or exc
        raise ConfigError(f'motion.driver = "gpio-stepper": cannot open the Pi\'s GPIO ({cause})') from exc
