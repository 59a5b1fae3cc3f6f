"""A step/direction stepper driver (A4988, DRV8825, TMC2209 in step mode) on Raspberry Pi GPIO.

Outputs (gpiozero ``DigitalOutputDevice``): STEP, DIR, ENABLE; inputs (``DigitalInputDevice``): the
home switch and the two end-of-travel limit switches.  Every device gets the injected
``pin_factory`` (gpiozero's MockFactory in tests, LGPIOFactory on a Pi).

The position is the step count: this is an open-loop drive, so a stall is not seen directly; it
shows up as the home switch closing where it should not (lost home) or as a limit switch.  The
driver drops ENABLE itself, at once, when a limit switch closes in the direction of travel, and on
every `disable()` and `aclose()`.  Losing ENABLE loses the position reference (an unpowered stepper
can be pushed), so the axis must be homed again afterwards.

Pulses are generated in short bursts every ``tick_s`` to follow the trapezoidal profile: the count
and direction are exact, the spacing within a burst is not.  That is fine for a slow rail with a
microstepping driver; a rig that needs smooth high step rates should let a PLC or a motion
controller generate the pulses (the ``plc-axis`` driver).
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Any

from edge.clock import Clock
from edge.errors import ConfigError
from edge.log import get_logger
from edge.motion.config import GpioStepperSection, RailSection
from edge.motion.driver import DriveStatus
from edge.motion.errors import DriveError
from edge.motion.profile import BrakeProfile, TrapezoidProfile
from edge.typing import PinFactory

if TYPE_CHECKING:
    from edge.motion.config import MotionSection
    from edge.motion.driver import AxisDriver
    from edge.motion.registry import DriverParts

log = get_logger("motion.gpio_stepper")


class GpioStepperDriver:
    """The rail's stepper on GPIO; positions in degrees, counted in microsteps."""

    native_homing = False

    def __init__(
        self, cfg: GpioStepperSection, rail: RailSection, *, clock: Clock, pin_factory: PinFactory | None
    ) -> None:
        from gpiozero import DigitalInputDevice, DigitalOutputDevice
        from gpiozero.exc import GPIOZeroError

        if pin_factory is None:
            raise ConfigError("gpio-stepper: no pin factory given (pass gpiozero's LGPIOFactory on a Pi)")
        self.steps_per_deg = cfg.steps_per_deg
        for label, speed in (
            ("speed_deg_s", rail.speed_deg_s),
            ("homing_speed_deg_s", rail.homing_speed_deg_s),
        ):
            rate = speed * self.steps_per_deg
            if rate > cfg.max_step_rate_hz:
                raise ConfigError(
                    f"motion.rail.{label} = {speed:g} deg/s needs {rate:.0f} steps/s at "
                    f"{self.steps_per_deg:g} steps/deg, above motion.gpio_stepper.max_step_rate_hz "
                    f"= {cfg.max_step_rate_hz:g}"
                )
        self._clock = clock
        self._tick_s = cfg.tick_s
        self._dir_positive_high = cfg.dir_positive_high
        self._devices: list[Any] = []

        def out(pin: int | str, **kw: Any) -> Any:
            dev = DigitalOutputDevice(pin, initial_value=False, pin_factory=pin_factory, **kw)
            self._devices.append(dev)
            return dev

        def inp(pin: int | str) -> Any:
            dev = DigitalInputDevice(pin, pull_up=cfg.switches_pull_up, pin_factory=pin_factory)
            self._devices.append(dev)
            return dev

        try:
            # ENABLE first, so the driver stage is held off while the rest is set up
            self._enable = out(cfg.enable_pin, active_high=cfg.enable_active_high)
            self._step = out(cfg.step_pin)
            self._dir = out(cfg.dir_pin)
            self._home = inp(cfg.home_pin)
            self._limit_min = inp(cfg.limit_min_pin)
            self._limit_max = inp(cfg.limit_max_pin)
        except GPIOZeroError as exc:
            self._close_devices()
            raise ConfigError(f"gpio-stepper: cannot open the pins ({exc})") from exc
        self._steps = 0
        self._homed = False
        self._segment: TrapezoidProfile | BrakeProfile | None = None
        self._seg_t0 = 0.0
        self._accel = rail.accel_deg_s2 * self.steps_per_deg
        self._target_steps = 0
        self._pulser: asyncio.Task[None] | None = None
        self._fault: str | None = None
        self._limit_tripped = False
        self._direction = 0
        self.pulses = 0  # total step pulses sent, for diagnostics

    # -- AxisDriver -----------------------------------------------------------------------------

    async def enable(self) -> None:
        if self._fault is not None:
            raise DriveError(
                f"gpio-stepper: cannot energise with a fault ({self._fault}); the axis must reset"
            )
        self._enable.on()

    async def disable(self) -> None:
        self._de_energise()

    async def begin_move(self, target: float, speed: float, accel: float) -> None:
        if not self._enable.value:
            raise DriveError("gpio-stepper: move commanded while de-energised")
        if self._pulser is not None and not self._pulser.done():
            raise DriveError("gpio-stepper: move commanded while moving")
        target_steps = round(target * self.steps_per_deg)
        self._accel = accel * self.steps_per_deg
        self._start(
            TrapezoidProfile(
                float(self._steps), float(target_steps), speed * self.steps_per_deg, self._accel
            ),
            target_steps,
        )

    async def begin_home(self, speed: float) -> None:
        raise DriveError("gpio-stepper has no native homing; the axis homes by switch")

    async def halt(self) -> None:
        if self._pulser is None or self._pulser.done() or self._segment is None:
            return
        _, vel = self._segment.at(self._clock.now() - self._seg_t0)
        brake = BrakeProfile(float(self._steps), vel, self._accel)
        self._pulser.cancel()
        await asyncio.gather(self._pulser, return_exceptions=True)
        end = round(brake.at(brake.duration)[0])
        self._start(brake, end)

    async def set_position(self, position: float) -> None:
        self._steps = round(position * self.steps_per_deg)
        self._homed = True

    async def read_status(self) -> DriveStatus:
        try:
            home = bool(self._home.is_active)
            limit = bool(self._limit_min.is_active or self._limit_max.is_active) or self._limit_tripped
        except Exception as exc:  # a pin that cannot be read is a drive failure
            raise DriveError(f"gpio-stepper: cannot read the switches ({exc})") from exc
        return DriveStatus(
            position=self._steps / self.steps_per_deg,
            moving=self._pulser is not None and not self._pulser.done(),
            homed=self._homed,
            home_switch=home,
            limit_switch=limit,
            fault=self._fault,
        )

    async def aclose(self) -> None:
        if not self._devices:  # already closed
            return
        try:
            self._de_energise()
            if self._pulser is not None:
                self._pulser.cancel()
                await asyncio.gather(self._pulser, return_exceptions=True)
        finally:
            self._close_devices()

    async def clear_fault(self) -> None:
        self._fault = None
        self._limit_tripped = False

    def __repr__(self) -> str:
        return (
            f"GpioStepperDriver(steps={self._steps}, enabled={bool(self._enable.value)}, "
            f"homed={self._homed}, fault={self._fault!r})"
        )

    # -- pulse generation -----------------------------------------------------------------------

    def _start(self, segment: TrapezoidProfile | BrakeProfile, target_steps: int) -> None:
        self._segment = segment
        self._seg_t0 = self._clock.now()
        self._target_steps = target_steps
        self._pulser = asyncio.get_running_loop().create_task(
            self._pulse(segment, target_steps), name="stepper"
        )

    async def _pulse(self, segment: TrapezoidProfile | BrakeProfile, target_steps: int) -> None:
        try:
            while True:
                t = self._clock.now() - self._seg_t0
                want = target_steps if t >= segment.duration else round(segment.at(t)[0])
                if not self._emit(want - self._steps):
                    return
                if t >= segment.duration and self._steps == target_steps:
                    return
                await self._clock.sleep(self._tick_s)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # any failure while pulsing: motor off
            self._fault = f"pulse generation failed: {exc}"
            self._de_energise()

    def _emit(self, delta: int) -> bool:
        """Send ``delta`` steps; False when a limit switch stopped the motor."""
        if delta == 0:
            return True
        direction = 1 if delta > 0 else -1
        if direction != self._direction:
            self._dir.value = (direction > 0) == self._dir_positive_high
            self._direction = direction
        limit = self._limit_max if direction > 0 else self._limit_min
        for _ in range(abs(delta)):
            if limit.is_active:
                # never step into a closed limit switch; the axis sees limit_switch and latches a fault
                self._limit_tripped = True
                log.error("limit_switch_stop", direction=direction, steps=self._steps)
                self._de_energise()
                return False
            self._step.on()
            self._step.off()
            self._steps += direction
            self.pulses += 1
        return True

    def _de_energise(self) -> None:
        was_on = bool(self._enable.value)
        self._enable.off()
        if was_on:
            self._homed = False  # an unpowered stepper can be moved by hand: the count is no longer true
            log.info("enable_dropped", fault=self._fault, steps=self._steps)
        if self._pulser is not None and not self._pulser.done() and self._pulser is not _current_task():
            self._pulser.cancel()

    def _close_devices(self) -> None:
        for dev in reversed(self._devices):
            try:
                dev.close()
            except Exception as exc:  # closing the rest matters more than one device's error
                log.warning("close_failed", device=repr(dev), error=str(exc))
        self._devices.clear()


def _current_task() -> asyncio.Task[Any] | None:
    try:
        return asyncio.current_task()
    except RuntimeError:
        return None


async def open_gpio_stepper(cfg: MotionSection, parts: DriverParts) -> tuple[AxisDriver, AxisDriver | None]:
    """The ``gpio-stepper`` entry of the axis-driver registry: the rail only, on the injected pin
    factory or, without one, the Pi's own (lgpio)."""
    pin_factory = parts.pin_factory if parts.pin_factory is not None else _pi_pin_factory()
    return GpioStepperDriver(cfg.gpio_stepper, cfg.rail, clock=parts.clock, pin_factory=pin_factory), None


def _pi_pin_factory() -> PinFactory:
    """gpiozero's lgpio back-end, the one a Raspberry Pi 4/5 uses."""
    from edge.gpio.base import GpioError
    from edge.gpio.factory import make_pin_factory

    try:
        return make_pin_factory("lgpio")
    except GpioError as exc:  # no lgpio, or an lgpio error off a Pi: name the library's own words
        cause = exc.__cause__ or exc
        raise ConfigError(f'motion.driver = "gpio-stepper": cannot open the Pi\'s GPIO ({cause})') from exc
