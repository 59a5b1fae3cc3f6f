"""The gpio-stepper driver against gpiozero's MockFactory, with a mock rail that moves on step pulses."""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import Iterator
from typing import Any

import pytest
from gpiozero.pins.mock import MockFactory, MockPin

from edge.clock import VirtualClock
from edge.errors import ConfigError
from edge.faults import FaultCode
from edge.motion.base import AxisFault, DriveError, MoveRejected, RailAxis
from edge.motion.config import GpioStepperSection, RailSection
from edge.motion.gpio_stepper import GpioStepperDriver
from tests.motion.helpers import ScriptedGate

CFG = GpioStepperSection(tick_s=0.005)  # 5.5556 full steps/deg × 16 = 88.89 steps/deg
RAIL = RailSection(homing_speed_deg_s=30.0, speed_deg_s=60.0, accel_deg_s2=240.0, settle_s=0.05)
SPD = CFG.steps_per_deg


class MockRail:
    """The mechanism behind the pins: moves one microstep per STEP pulse while ENABLE is asserted."""

    def __init__(self, factory: MockFactory, *, start_deg: float, limit_max_deg: float = 100.0) -> None:
        self.factory = factory
        self.true_steps = round(start_deg * SPD)
        self.home_edge_deg = RAIL.home_switch_deg
        self.limit_min_deg = -100.0
        self.limit_max_deg = limit_max_deg
        self.step_pin = factory.pin(CFG.step_pin, pin_class=StepPin, rail=self)
        self.dir_pin = factory.pin(CFG.dir_pin)
        self.enable_pin = factory.pin(CFG.enable_pin)
        self.home_pin = factory.pin(CFG.home_pin)
        self.limit_min_pin = factory.pin(CFG.limit_min_pin)
        self.limit_max_pin = factory.pin(CFG.limit_max_pin)

    @property
    def true_deg(self) -> float:
        return self.true_steps / SPD

    @property
    def energised(self) -> bool:
        return self.enable_pin.state == CFG.enable_active_high

    def rising_edges(self) -> int:
        s = self.step_pin.states
        return sum(1 for a, b in itertools.pairwise(s) if not a.state and b.state)

    def on_step(self) -> None:
        if self.energised:
            self.true_steps += 1 if self.dir_pin.state == CFG.dir_positive_high else -1
        self.update_switches()

    def update_switches(self) -> None:
        # switches close to ground (pulled up): closed = low
        for pin, closed in (
            (self.home_pin, self.true_deg <= self.home_edge_deg),
            (self.limit_min_pin, self.true_deg <= self.limit_min_deg),
            (self.limit_max_pin, self.true_deg >= self.limit_max_deg),
        ):
            if pin.function == "input":
                pin.drive_low() if closed else pin.drive_high()


class StepPin(MockPin):
    """A STEP input of the driver stage: each rising edge moves the mock rail."""

    def __init__(self, factory: Any, info: Any, rail: MockRail | None = None) -> None:
        super().__init__(factory, info)
        self.rail = rail

    def _change_state(self, value: bool) -> bool:
        changed: bool = super()._change_state(value)
        if changed and value and self.rail is not None:
            self.rail.on_step()
        return changed


@pytest.fixture
def factory() -> Iterator[MockFactory]:
    f = MockFactory()
    yield f
    f.close()


def make(factory: MockFactory, clock: VirtualClock, rail: MockRail) -> tuple[RailAxis, GpioStepperDriver]:
    driver = GpioStepperDriver(CFG, RAIL, clock=clock, pin_factory=factory)
    rail.update_switches()
    return RailAxis("rail", driver, RAIL.tuning(), clock=clock, gate=ScriptedGate()), driver


def test_pulses_and_direction_follow_the_moves(factory: MockFactory) -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        mech = MockRail(factory, start_deg=20.0)
        axis, _driver = make(factory, clock, mech)
        assert not mech.energised  # ENABLE is held off from the moment the pin is opened
        await axis.home()
        assert axis.homed and mech.true_deg == pytest.approx(0.0, abs=0.05)
        mech.step_pin.clear_states()
        await axis.move_to(10.0)
        assert mech.rising_edges() == 889  # round(10 deg × 88.89 steps/deg)
        assert mech.dir_pin.state is True  # positive direction is DIR high
        mech.step_pin.clear_states()
        await axis.move_to(-5.0)
        assert mech.rising_edges() == 1333
        assert mech.dir_pin.state is False
        assert axis.position_deg == pytest.approx(-5.0, abs=1 / SPD)
        assert mech.true_deg == pytest.approx(-5.0, abs=0.05)
        assert mech.energised
        await axis.aclose()
        assert not mech.energised

    asyncio.run(scenario())


def test_enable_drops_at_once_on_a_limit_switch_and_no_pulse_follows(factory: MockFactory) -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        mech = MockRail(factory, start_deg=0.0, limit_max_deg=30.0)  # a switch mounted where it should not be
        axis, _driver = make(factory, clock, mech)
        await axis.home()
        with pytest.raises(AxisFault) as info:
            await axis.move_to(60.0)
        assert info.value.code is FaultCode.AXIS_LIMIT_SWITCH
        assert not mech.energised
        assert mech.true_deg == pytest.approx(30.0, abs=0.02)  # not one step into the switch
        edges = mech.rising_edges()
        await clock.sleep(1.0)
        assert mech.rising_edges() == edges
        # de-energised, the step count is no longer trusted: after the reset the axis must home again
        await axis.clear_fault()
        with pytest.raises(MoveRejected, match="rail axis is not homed"):
            await axis.move_to(0.0)
        assert not axis.homed

    asyncio.run(scenario())


def test_enable_drops_when_the_home_reference_is_lost(factory: MockFactory) -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        mech = MockRail(factory, start_deg=0.0)
        axis, _ = make(factory, clock, mech)
        await axis.home()
        mech.true_steps -= round(15 * SPD)  # the belt skipped 15 deg while the count did not
        with pytest.raises(AxisFault) as info:
            await axis.move_to(-85.0)
        assert info.value.code is FaultCode.AXIS_LOST_HOME
        assert "past its edge at -92 deg" in info.value.cause
        assert not mech.energised and not axis.homed

    asyncio.run(scenario())


def test_a_move_while_de_energised_is_a_drive_error(factory: MockFactory) -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        MockRail(factory, start_deg=0.0)
        driver = GpioStepperDriver(CFG, RAIL, clock=clock, pin_factory=factory)
        with pytest.raises(DriveError, match="move commanded while de-energised"):
            await driver.begin_move(10.0, 10.0, 10.0)
        await driver.aclose()
        await driver.aclose()  # closing twice is harmless

    asyncio.run(scenario())


def test_step_rate_beyond_the_limit_is_a_config_error(factory: MockFactory) -> None:
    fast = RailSection(speed_deg_s=180.0)
    slow_pins = GpioStepperSection(microsteps=256, max_step_rate_hz=20000)
    with pytest.raises(ConfigError) as info:
        GpioStepperDriver(slow_pins, fast, clock=VirtualClock(), pin_factory=factory)
    assert str(info.value) == (
        "motion.rail.speed_deg_s = 180 deg/s needs 256002 steps/s at 1422.23 steps/deg, above "
        "motion.gpio_stepper.max_step_rate_hz = 20000"
    )


def test_missing_pin_factory_and_bad_pins_are_config_errors(factory: MockFactory) -> None:
    with pytest.raises(ConfigError, match="no pin factory given"):
        GpioStepperDriver(CFG, RAIL, clock=VirtualClock(), pin_factory=None)
    with pytest.raises(ConfigError, match=r"^gpio-stepper: cannot open the pins"):
        GpioStepperDriver(
            GpioStepperSection(home_pin="GPIO99"), RAIL, clock=VirtualClock(), pin_factory=factory
        )
    # the pins opened before the bad one were released again
    GpioStepperDriver(CFG, RAIL, clock=VirtualClock(), pin_factory=factory)
