"""One contract, every back-end: the same Axis behaviour on sim, gpio-stepper and plc-axis (virtual time)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
from gpiozero.pins.mock import MockFactory

from edge.clock import VirtualClock
from edge.motion.base import AxisState, MotionRefused, MotionStopped, MoveRejected
from edge.motion.config import RailSection, SimSection
from edge.motion.gpio_stepper import GpioStepperDriver
from edge.motion.plc_axis import PlcAxisDriver
from edge.motion.rig import RailAxis
from edge.packml import MoveKind
from tests.motion.helpers import ScriptedGate, sim_rail
from tests.motion.mock_rail import CFG, RAIL, MockRail
from tests.motion.plc_emulator import PlcAxisProgram, ScriptedRegisters


@dataclass
class Backend:
    axis: RailAxis
    gate: ScriptedGate
    energised: Callable[[], bool]
    motion_commands: Callable[[], int]  # how many moves/requests the drive has been given


def _sim(clock: VirtualClock, factory: MockFactory) -> Backend:
    gate = ScriptedGate()
    axis, sim = sim_rail(clock, gate=gate, rail=RAIL, sim=SimSection(overshoot_deg=0.1))
    return Backend(axis, gate, lambda: sim.energised, lambda: len(sim.moves))


def _gpio(clock: VirtualClock, factory: MockFactory) -> Backend:
    gate = ScriptedGate()
    mech = MockRail(factory, start_deg=15.0)
    driver = GpioStepperDriver(CFG, RAIL, clock=clock, pin_factory=factory)
    mech.update_switches()
    axis = RailAxis("rail", driver, RAIL.tuning(), clock=clock, gate=gate)
    return Backend(axis, gate, lambda: mech.energised, lambda: driver.pulses)


def _plc(clock: VirtualClock, factory: MockFactory) -> Backend:
    gate = ScriptedGate()
    plc = PlcAxisProgram(home_time_s=0.3)
    regs = ScriptedRegisters(plc, clock)
    driver = PlcAxisDriver(
        "rail", regs, clock=clock, base_register=100, counts_per_unit=100, span=(-90, 90), owns=True
    )
    axis = RailAxis("rail", driver, RAIL.tuning(), clock=clock, gate=gate)

    def energised() -> bool:
        return bool(regs.memory[0] & 0x08)

    return Backend(axis, gate, energised, lambda: len(plc.requests))


BACKENDS = {"sim": _sim, "gpio-stepper": _gpio, "plc-axis": _plc}


@pytest.fixture(params=sorted(BACKENDS))
def make_backend(request: pytest.FixtureRequest) -> Iterator[Callable[[VirtualClock], Backend]]:
    factory = MockFactory()
    yield lambda clock: BACKENDS[request.param](clock, factory)
    factory.close()


def test_home_then_visit_the_capture_angles(make_backend: Callable[[VirtualClock], Backend]) -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        b = make_backend(clock)
        assert not b.energised() and b.axis.state is AxisState.IDLE
        await b.axis.home()
        for target in (-60.0, 0.0, 60.0):
            await b.axis.move_to(target)
            assert b.axis.ready_for_capture
            assert b.axis.position_deg == pytest.approx(target, abs=RAIL.in_position_tol_deg)
        await b.axis.aclose()
        assert not b.energised()

    asyncio.run(scenario())


def test_bad_targets_and_refusals_command_no_motion(make_backend: Callable[[VirtualClock], Backend]) -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        b = make_backend(clock)
        with pytest.raises(MoveRejected, match="not homed"):
            await b.axis.move_to(10.0)
        await b.axis.home()
        before = b.motion_commands()
        for bad in (float("nan"), 91.0, -1e9):
            with pytest.raises(MoveRejected):
                await b.axis.move_to(bad)
        b.gate.refuse_start = True
        for kind in (MoveKind.CAPTURE, MoveKind.JOG, MoveKind.CALIBRATE):
            with pytest.raises(MotionRefused):
                await b.axis.move_to(10.0, kind=kind)
        with pytest.raises(MotionRefused):
            await b.axis.home()
        assert b.motion_commands() == before
        await b.axis.aclose()

    asyncio.run(scenario())


def test_an_interlock_drop_mid_move_de_energises(make_backend: Callable[[VirtualClock], Backend]) -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        b = make_backend(clock)
        await b.axis.home()
        b.gate.trip_after = b.gate.checks + 20
        with pytest.raises(MotionStopped, match="stopped by interlock"):
            await b.axis.move_to(60.0)
        assert not b.energised()
        await b.axis.aclose()

    asyncio.run(scenario())


def test_stop_mid_move_leaves_a_usable_axis(make_backend: Callable[[VirtualClock], Backend]) -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        b = make_backend(clock)
        await b.axis.home()
        task = asyncio.create_task(b.axis.move_to(60.0))
        await clock.sleep(0.4)
        await b.axis.stop()
        with pytest.raises(MotionStopped, match=r"\(stop requested\)"):
            await task
        await b.axis.move_to(-30.0)
        assert b.axis.position_deg == pytest.approx(-30.0, abs=RAIL.in_position_tol_deg)
        await b.axis.aclose()

    asyncio.run(scenario())


def test_rail_section_defaults_are_a_valid_tuning() -> None:
    tuning = RailSection().tuning()
    assert tuning.move_timeout_s(120.0) == pytest.approx((4.0 + 0.5) * 1.5 + 1.0)  # 120° at 30°/s, 60°/s²
