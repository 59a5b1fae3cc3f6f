"""The gpio-stepper driver against gpiozero's MockFactory, with a mock rail that moves on step pulses."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import pytest
from gpiozero.pins.mock import MockFactory

from edge.clock import VirtualClock
from edge.errors import ConfigError
from edge.faults import FaultCode
from edge.motion.base import AxisFault, DriveError, MoveRejected
from edge.motion.config import GpioStepperSection, RailSection
from edge.motion.gpio_stepper import GpioStepperDriver
from edge.motion.rig import RailAxis
from tests.motion.helpers import ScriptedGate
from tests.motion.mock_rail import CFG, RAIL, SPD, MockRail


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
