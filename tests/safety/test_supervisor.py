"""The supervisor with a simulated rig, in virtual time: trips, latches, resets that never move."""

from __future__ import annotations

import asyncio
import contextlib
import re
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import Any

import pytest
from structlog.testing import capture_logs

from edge.clock import VirtualClock
from edge.config import config_from_dict
from edge.faults import FaultCode
from edge.motion.base import AxisState, MotionStopped
from edge.motion.drivers import open_rig
from edge.motion.rig import Rig
from edge.motion.sim import SimAxisDriver, SimFault
from edge.packml import MoveKind
from edge.safety import build_supervisor
from edge.safety.interlock import Interlock, InterlockOpen, LatchedFault, Permissive, Reading, ResetRefused
from edge.safety.signals import SignalTable
from edge.safety.sim import SimulatedPlantIO
from edge.safety.supervisor import SafetySupervisor


@dataclass
class Station:
    clock: VirtualClock
    signals: SignalTable
    supervisor: SafetySupervisor
    rig: Rig
    plant: SimulatedPlantIO

    @property
    def rail_sim(self) -> SimAxisDriver:
        drv = self.rig.rail._driver
        assert isinstance(drv, SimAxisDriver)
        return drv


@contextlib.asynccontextmanager
async def station(lift: bool = False) -> AsyncIterator[Station]:
    clock = VirtualClock()
    cfg = config_from_dict({"motion": {"lift": {"enabled": lift}}})
    signals = SignalTable()
    sup = build_supervisor(cfg.safety, clock=clock, signals=signals)
    rig = await open_rig(cfg.motion, clock=clock, gate=sup)
    sup.attach(rig)
    plant = SimulatedPlantIO(cfg.safety, signals, clock=clock)
    plant.publish()
    st = Station(clock, signals, sup, rig, plant)
    tasks = [asyncio.create_task(plant.run()), asyncio.create_task(sup.run())]
    await clock.sleep(0.05)
    try:
        yield st
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await rig.aclose()
        sup.close()


def run(scenario: Callable[[], Awaitable[Any]]) -> Any:
    return asyncio.run(scenario())  # type: ignore[arg-type]


def test_guard_opened_mid_move_stops_latches_and_reset_never_moves() -> None:
    async def scenario() -> None:
        async with station() as st:
            rail, sim = st.rig.rail, st.rail_sim
            await rail.home()
            move = asyncio.create_task(rail.move_to(60.0))
            await st.clock.sleep(1.0)
            with capture_logs() as logs:
                st.plant.guard_closed = False
                st.plant.publish()  # the fieldbus delivers the change
                dropped_at = st.clock.now()
                with pytest.raises(MotionStopped, match="GUARD_OPEN"):
                    await move
            stopped_after = st.clock.now() - dropped_at
            assert stopped_after <= 0.03  # within one poll of the axis or the supervisor
            assert not sim.energised and rail.state is AxisState.IDLE
            latched = st.supervisor.interlock.latched
            assert latched is not None and latched.code is FaultCode.GUARD_OPEN
            assert latched.cause == "guard_closed dropped during motion: signal io.guard_closed = False"
            events = [e["event"] for e in logs]
            assert "permissive_dropped" in events and "fault_latched" in events
            assert st.supervisor.status().fault_code is FaultCode.GUARD_OPEN

            # refused while latched, and the reset is refused while the guard is still open
            with pytest.raises(InterlockOpen, match="no_latched_fault does not hold"):
                await rail.move_to(0.0)
            with pytest.raises(ResetRefused, match="guard_closed does not hold"):
                await st.supervisor.reset()
            st.plant.guard_closed = True
            await st.clock.sleep(1.0)  # the de-energised rig coasts to rest
            moves, pos = len(sim.moves), sim.true_position
            cleared = await st.supervisor.reset()
            assert cleared is latched
            await st.clock.sleep(1.0)
            assert len(sim.moves) == moves and sim.true_position == pytest.approx(pos)  # reset moved nothing
            assert not sim.energised
            assert st.supervisor.status().permitted
            await rail.move_to(60.0)
            assert rail.ready_for_capture

    run(scenario)


def test_motion_refused_while_a_permissive_does_not_hold() -> None:
    async def scenario() -> None:
        async with station() as st:
            st.plant.conveyor_running = True
            st.plant.publish()
            with pytest.raises(InterlockOpen) as info:
                await st.rig.rail.home()
            assert info.value.code is FaultCode.CONVEYOR_RUNNING
            assert st.rail_sim.moves == []
            assert st.supervisor.interlock.latched is None  # refusing at rest latches nothing
            st.plant.conveyor_running = False
            st.plant.publish()
            # the axis refuses an unhomed move itself; the gate refuses it too, independently
            with pytest.raises(InterlockOpen, match=r"rig_homed does not hold \(rig not homed\)"):
                st.supervisor.require_start("rail", MoveKind.CAPTURE)
            st.supervisor.require_start("rail", MoveKind.HOME)

    run(scenario)


def test_plc_heartbeat_loss_trips_the_move() -> None:
    async def scenario() -> None:
        async with station() as st:
            await st.rig.rail.home()
            move = asyncio.create_task(st.rig.rail.move_to(-60.0))
            await st.clock.sleep(0.5)
            st.plant.plc_alive = False
            with pytest.raises(MotionStopped):
                await move
            latched = st.supervisor.interlock.latched
            assert latched is not None and latched.code is FaultCode.PLC_HEARTBEAT_STALE
            assert "unchanged for 1.0" in latched.cause

    run(scenario)


def test_estop_at_rest_latches_and_needs_reset() -> None:
    async def scenario() -> None:
        async with station() as st:
            await st.rig.rail.home()
            st.plant.estop_healthy = False
            await st.clock.sleep(0.15)
            st.plant.estop_healthy = True
            await st.clock.sleep(0.15)
            latched = st.supervisor.interlock.latched
            assert latched is not None and latched.code is FaultCode.ESTOP_CHAIN_OPEN
            with pytest.raises(InterlockOpen):
                await st.rig.rail.move_to(30.0)
            await st.supervisor.reset()
            await st.rig.rail.move_to(30.0)

    run(scenario)


def test_an_axis_fault_is_latched_by_the_supervisor_and_cleared_by_reset() -> None:
    async def scenario() -> None:
        async with station() as st:
            rail = st.rig.rail
            await rail.home()
            st.rail_sim.inject(SimFault.STALL, after=15.0)
            with pytest.raises(Exception, match="AXIS_STALL"):
                await rail.move_to(60.0)
            await st.clock.sleep(0.05)
            latched = st.supervisor.interlock.latched
            assert latched is not None and latched.code is FaultCode.AXIS_STALL
            assert re.match(
                r"rail: move to 60 deg: position stuck at 1[45]\.\d{3} deg for 0\.5\d s", latched.cause
            )
            await st.supervisor.reset()
            assert rail.fault is None and st.supervisor.interlock.latched is None
            await rail.move_to(0.0)

    run(scenario)


def test_supervisor_trips_every_moving_axis() -> None:
    async def scenario() -> None:
        async with station(lift=True) as st:
            rail, lift = st.rig.rail, st.rig.lift
            assert lift is not None
            await rail.home()
            await lift.home()
            moves = [asyncio.create_task(rail.move_to(-60.0)), asyncio.create_task(lift.move_to(250.0))]
            await st.clock.sleep(0.5)
            st.plant.estop_healthy = False
            results = await asyncio.gather(*moves, return_exceptions=True)
            assert all(isinstance(r, MotionStopped) for r in results), results
            assert not any(a._driver.energised for a in st.rig.axes)  # type: ignore[attr-defined]
            assert st.supervisor.snapshot()[Permissive.ESTOP_HEALTHY].holds is False

    run(scenario)


def test_a_station_starts_with_the_estop_fault_latched_until_its_input_is_read_and_reset() -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        signals = SignalTable()
        cfg = config_from_dict({})
        sup = build_supervisor(cfg.safety, clock=clock, signals=signals)
        await sup.poll_once()  # nothing received from the PLC yet
        latched = sup.interlock.latched
        assert latched is not None and latched.code is FaultCode.ESTOP_CHAIN_OPEN
        assert latched.cause == "estop_healthy dropped: signal io.estop_healthy has never been received"
        with pytest.raises(ResetRefused, match="estop_healthy does not hold"):
            await sup.reset()
        signals.set("io.estop_healthy", True, clock.now())
        signals.set("io.guard_closed", True, clock.now())
        signals.set("plc.conveyor_running", False, clock.now())
        signals.set("plc.heartbeat", 1, clock.now())
        assert await sup.reset() is latched
        assert sup.status().missing == ((Permissive.RIG_HOMED, "no source configured"),)

    run(scenario)


class _BrokenSource:
    def read(self, now_s: float) -> Reading:
        raise RuntimeError("driver bug")

    def close(self) -> None:
        return None


def test_a_source_that_raises_reads_as_not_holding() -> None:
    async def scenario() -> None:
        async with station() as st:
            await st.rig.rail.home()
            move = asyncio.create_task(st.rig.rail.move_to(60.0))
            await st.clock.sleep(0.3)
            st.supervisor._sources[Permissive.GUARD_CLOSED] = _BrokenSource()
            with pytest.raises(MotionStopped):
                await move
            latched = st.supervisor.interlock.latched
            assert latched is not None and latched.code is FaultCode.GUARD_OPEN
            assert (
                latched.cause == "guard_closed dropped during motion: source failed: RuntimeError: driver bug"
            )
            assert not st.rail_sim.energised

    run(scenario)


class _FailingInterlock(Interlock):
    """An interlock whose at-rest rule crashes once armed, standing in for a bug in the supervisor."""

    armed = False

    def observe_at_rest(self, snapshot: Mapping[Permissive, Reading], now_s: float) -> LatchedFault | None:
        if self.armed:
            raise KeyError("bug")
        return super().observe_at_rest(snapshot, now_s)


def test_a_failing_supervisor_latches_and_stops_the_rig() -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        signals = SignalTable()
        for name, value in (
            ("io.estop_healthy", True),
            ("io.guard_closed", True),
            ("plc.conveyor_running", False),
        ):
            signals.set(name, value, 0.0)
        interlock = _FailingInterlock()
        sources = {
            p: src
            for p, src in build_supervisor(
                config_from_dict({}).safety, clock=clock, signals=signals
            )._sources.items()
            if p is not Permissive.PLC_HEARTBEAT_FRESH
        }

        class _Beat:
            def read(self, now_s: float) -> Reading:
                return Reading(True, "test heartbeat")

            def close(self) -> None:
                return None

        sources[Permissive.PLC_HEARTBEAT_FRESH] = _Beat()
        sup = SafetySupervisor(sources, clock=clock, interlock=interlock)
        cfg = config_from_dict({}).motion
        rig = await open_rig(cfg, clock=clock, gate=sup)
        sup.attach(rig)

        async def refresh() -> None:
            while True:
                for name in ("io.estop_healthy", "io.guard_closed", "plc.conveyor_running"):
                    sig = signals.get(name)
                    assert sig is not None
                    signals.set(name, sig.value, clock.now())
                await clock.sleep(0.1)

        tasks = [asyncio.create_task(refresh()), asyncio.create_task(sup.run())]
        await rig.rail.home()
        move = asyncio.create_task(rig.rail.move_to(60.0))
        await clock.sleep(0.3)
        with capture_logs() as logs:
            interlock.armed = True
            with pytest.raises(MotionStopped):
                await move
        latched = sup.interlock.latched
        assert latched is not None and latched.code is FaultCode.SUPERVISOR_FAILED
        assert latched.cause == "the supervisor failed: KeyError: 'bug'"
        assert "supervisor_error" in [e["event"] for e in logs]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await rig.aclose()

    run(scenario)


def test_the_conveyor_running_between_bags_is_info_and_an_open_guard_at_rest_a_warning() -> None:
    async def scenario() -> None:
        async with station() as st:
            await st.rig.rail.home()
            with capture_logs() as logs:
                st.plant.conveyor_running = True  # between bags: the line brings the next one
                st.plant.publish()
                await st.clock.sleep(0.1)
                st.plant.guard_closed = False  # at rest, but nobody opens the guard by routine
                st.plant.publish()
                await st.clock.sleep(0.1)
            drops = {e["permissive"]: e["log_level"] for e in logs if e["event"] == "permissive_dropped"}
            assert drops == {"conveyor_stopped": "info", "guard_closed": "warning"}

    run(scenario)


def test_an_axis_stopped_at_rest_on_shutdown_is_info_and_a_trip_that_stops_a_move_a_warning() -> None:
    async def scenario() -> None:
        async with station() as st:
            rail = st.rig.rail
            await rail.home()
            with capture_logs() as logs:
                await rail.trip(FaultCode.NONE, "station shutting down")
            assert [e["log_level"] for e in logs if e["event"] == "interlock_trip"] == ["info"]
            move = asyncio.create_task(rail.move_to(60.0))
            await st.clock.sleep(0.5)
            with capture_logs() as logs:
                await rail.trip(FaultCode.NONE, "station shutting down")
                with contextlib.suppress(MotionStopped):
                    await move
            trips = [e["log_level"] for e in logs if e["event"] == "interlock_trip"]
            assert trips == ["warning"]

    run(scenario)
