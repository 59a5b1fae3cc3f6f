"""PackML in the station with scripted parts: commands in order, each acting state's work, and
Abort when a work fails.  No motion, no sockets; virtual time."""

from __future__ import annotations

import asyncio

import pytest

from edge.clock import VirtualClock
from edge.controller.acting import PackMLRunner, trip_rig
from edge.controller.sequencer import CycleSequencer
from edge.faults import FaultCode
from edge.fieldbus.base import CommandOutcome
from edge.motion.errors import MotionRefused
from edge.packml import Command, CommandRefusal, PackMLMachine, State, UnitMode

pytestmark = pytest.mark.anyio


class Axis:
    def __init__(self, name: str, fail: bool = False) -> None:
        self.name, self.fail = name, fail
        self.calls: list[str] = []

    async def trip(self, code: FaultCode, why: str) -> None:
        self.calls.append(f"trip {why}")
        if self.fail:
            raise RuntimeError("drive not answering")

    async def home(self) -> float:
        self.calls.append("home")
        return -90.0


class Rig:
    def __init__(self, fail_rail: bool = False) -> None:
        self.rail, self.lift = Axis("rail", fail_rail), Axis("lift")
        self.axes = (self.rail, self.lift)

    async def stop(self) -> None:
        self.rail.calls.append("stop")


class Supervisor:
    def __init__(self, refuse: bool = False) -> None:
        self.refuse = refuse

    async def reset(self) -> None:
        if self.refuse:
            raise MotionRefused(
                "reset refused: estop_healthy does not hold", FaultCode.ESTOP_CHAIN_OPEN, "open"
            )


def _runner(rig: Rig, supervisor: Supervisor) -> PackMLRunner:
    return PackMLRunner(
        machine=PackMLMachine(),
        sequencer=CycleSequencer([0.0]),
        supervisor=supervisor,  # type: ignore[arg-type]
        rig=rig,  # type: ignore[arg-type]
        clock=VirtualClock(),
    )


async def _settle(runner: PackMLRunner) -> None:
    while runner.acting is not None and not runner.acting.done():
        await asyncio.sleep(0)


async def test_reset_homes_the_rail_and_the_lift_then_idles() -> None:
    rig = Rig()
    runner = _runner(rig, Supervisor())
    assert runner.apply(Command.RESET, "test")
    await _settle(runner)
    assert runner.machine.state is State.IDLE
    assert rig.rail.calls == ["home"] and rig.lift.calls == ["home"]
    assert not runner.apply(Command.CLEAR, "test")  # illegal in Idle: refused, state unchanged
    assert runner.machine.state is State.IDLE


async def test_a_refused_reset_aborts_and_abort_trips_every_axis_even_if_one_fails() -> None:
    rig = Rig(fail_rail=True)
    runner = _runner(rig, Supervisor(refuse=True))
    runner.submit(Command.RESET, "plc")
    task = asyncio.ensure_future(runner.run())
    try:
        for _ in range(100):
            await asyncio.sleep(0)
            await _settle(runner)
            if runner.machine.state is State.ABORTED:
                break
        assert runner.machine.state is State.ABORTED
        assert rig.rail.calls == ["trip PackML Abort"] and rig.lift.calls == ["trip PackML Abort"]
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def test_trip_rig_reaches_every_axis() -> None:
    rig = Rig(fail_rail=True)
    await trip_rig(rig, "station shutting down")  # type: ignore[arg-type]
    assert rig.lift.calls == ["trip station shutting down"]


async def test_a_peers_commands_leave_their_verdict_for_the_buses() -> None:
    rig = Rig()
    runner = _runner(rig, Supervisor())
    assert runner.last_outcome is None
    assert not runner.judge(Command.START, "modbus")  # Stopped: Start has no transition
    assert runner.last_outcome == CommandOutcome(1, 2, CommandRefusal.NOT_IN_STATE, "modbus")
    assert runner.judge(Command.RESET, "opcua")
    await _settle(runner)
    assert runner.last_outcome == CommandOutcome(2, 1, CommandRefusal.NONE, "opcua")
    assert runner.last_outcome.accepted
    runner.machine.set_mode(UnitMode.MANUAL)
    assert not runner.judge(Command.START, "cli")  # Manual does not offer Start
    assert runner.last_outcome == CommandOutcome(3, 2, CommandRefusal.NOT_IN_UNIT_MODE, "cli")
    # The station's own commands (an abort on fault) are not a peer's and leave the verdict alone.
    assert runner.apply(Command.ABORT, "interlock")
    assert runner.last_outcome.serial == 3


async def test_a_command_refused_on_every_scan_is_logged_once_not_once_a_scan() -> None:
    from structlog.testing import capture_logs

    runner = _runner(Rig(), Supervisor())
    with capture_logs() as logs:
        for _ in range(50):  # a PLC writing Start into a Stopped station every scan
            assert not runner.judge(Command.START, "modbus")
        assert not runner.judge(Command.START, "cli")  # another source: its own first line
    refused = [(e["command"], e["source"]) for e in logs if e["event"] == "command_refused"]
    assert refused == [("START", "modbus"), ("START", "cli")]
    assert runner.last_outcome is not None and runner.last_outcome.serial == 51  # each still judged
