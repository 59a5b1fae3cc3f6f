"""The station shell alone: the real `Station` over the in-memory fieldbus, in virtual time.

No sockets but the control channel's: the PLC is a test injecting events into `MemoryFieldbus`
(heartbeat, conveyor, commands, arrivals, acks), the e-stop and guard are MockFactory pins, the rail
is the sim driver and the camera replays a recorded capture.  What is checked is what the shell
does with its pure machines: PackML acting states, a bag's cycle end to end, one result shown until
acknowledged, and a latched fault turned into Abort.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from gpiozero.pins.mock import MockFactory

from edge.clock import VirtualClock
from edge.config import StationConfig
from edge.controller import sequencer as sq
from edge.controller.journal import Journal, JournalDb
from edge.controller.measure import MeasureWorker
from edge.controller.station import Station
from edge.faults import FaultCode
from edge.fieldbus.base import BagArrived, CommandReceived, PeerHeartbeat, PeerSignal, ResultAcknowledged
from edge.fieldbus.sim import MemoryFieldbus
from edge.motion.drivers import open_rig
from edge.packml import Command, State
from edge.results import ReasonCode, ResultStatus
from edge.safety import build_supervisor
from edge.safety.interlock import Permissive
from edge.safety.signals import SignalTable
from edge.vision.camera import open_configured_camera

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]

FIXTURE = Path(__file__).parents[1] / "fixtures" / "capture-320"
ESTOP_PIN, GUARD_PIN = 27, 22


def _cfg(tmp_path: Path) -> StationConfig:
    return StationConfig.model_validate(
        {
            "station": {"state_dir": str(tmp_path / "state")},
            # The rig the fixture was recorded on (tests/fixtures/capture-320/truth.json).
            "rig": {"radius_m": 0.5818, "axis_height_m": 0.0599},
            "control": {"socket_path": str(tmp_path / "control.sock")},
            # The e-stop and guard contacts are [safety] inputs here, so [gpio] does not claim them.
            "gpio": {"pin_factory": "mock", "estop_aux": {"enabled": False}, "guard": {"enabled": False}},
            "camera": {"driver": "replay", "replay": {"captures": str(FIXTURE)}},
            "motion": {
                "driver": "sim",
                "rail": {"speed_deg_s": 180.0, "accel_deg_s2": 1000.0, "settle_s": 0.05},
            },
            "safety": {
                "estop_healthy": {"source": "gpio", "pin": ESTOP_PIN},
                "guard_closed": {"source": "gpio", "pin": GUARD_PIN},
            },
            "cycle": {"measure_worker": "thread"},
        }
    )


@dataclass
class Rigged:
    station: Station
    bus: MemoryFieldbus
    clock: VirtualClock
    pins: MockFactory
    plc: dict[str, Any]

    def send(self, command: Command) -> None:
        self.bus.inject(CommandReceived(command, "plc"))

    async def until(self, what: str, cond: Callable[[], bool], timeout_s: float = 60.0) -> None:
        for _ in range(int(timeout_s / 0.05)):
            if cond():
                return
            await self.clock.sleep(0.05)
        raise AssertionError(f"never {what}: {self.station!r}")

    async def until_state(self, state: State) -> None:
        await self.until(f"reached {state.name}", lambda: self.station.machine.state is state)


@contextlib.asynccontextmanager
async def rigged_station(cfg: StationConfig, **station_kwargs: Any) -> AsyncIterator[Rigged]:
    """The real station on the simulated rig and camera, a `MemoryFieldbus` for the PLC, mock pins
    (e-stop healthy, guard shut) and the PLC's scan; ``station_kwargs`` go to `Station`."""
    Path(cfg.station.state_dir).mkdir(parents=True, exist_ok=True)
    clock, signals, pins = VirtualClock(), SignalTable(), MockFactory()
    supervisor = build_supervisor(cfg.safety, clock=clock, signals=signals, pin_factory=pins)
    rig = await open_rig(cfg.motion, clock=clock, gate=supervisor, pin_factory=pins)
    supervisor.attach(rig)
    camera = await open_configured_camera(cfg.camera, angle_deg=lambda: rig.rail.position_deg)
    bus = MemoryFieldbus()
    station = Station(
        cfg,
        clock=clock,
        fieldbus=bus,
        rig=rig,
        supervisor=supervisor,
        signals=signals,
        camera=camera,
        journal=Journal(Path(cfg.station.state_dir) / cfg.journal.file, hold=clock.hold),  # as assembled
        measurer=MeasureWorker(cfg, "thread"),
        **station_kwargs,
    )
    pins.pin(ESTOP_PIN).drive_low()  # both contacts closed: the chain is healthy, the guard shut
    pins.pin(GUARD_PIN).drive_low()
    plc: dict[str, Any] = {"conveyor_running": 0}

    async def plc_scan() -> None:  # what a PLC writes every scan: heartbeat and conveyor state
        beat = 0
        while True:
            beat += 1
            bus.inject(PeerHeartbeat(beat, "plc"))
            bus.inject(PeerSignal("conveyor_running", plc["conveyor_running"], "plc"))
            await clock.sleep(0.1)

    scan = asyncio.ensure_future(plc_scan())
    await station.start()
    try:
        yield Rigged(station, bus, clock, pins, plc)
    finally:
        await station.aclose()
        scan.cancel()
        await asyncio.gather(scan, return_exceptions=True)
        pins.close()


@pytest.fixture
async def rigged(tmp_path: Path) -> AsyncIterator[Rigged]:
    async with rigged_station(_cfg(tmp_path)) as r:
        yield r


async def _to_execute(r: Rigged) -> None:
    r.send(Command.RESET)
    await r.until_state(State.IDLE)  # Resetting homed the rig
    r.send(Command.START)
    await r.until_state(State.EXECUTE)
    await r.until("ready on the buses", lambda: (s := r.bus.status) is not None and s.ready)


async def test_a_bag_is_measured_shown_until_acknowledged_and_journalled_once(rigged: Rigged) -> None:
    st, bus = rigged.station, rigged.bus
    await _to_execute(rigged)
    assert st.rig.homed

    bus.inject(BagArrived("plc"))
    await rigged.until("published a result", lambda: len(bus.results) == 1)
    (shown,) = bus.results
    assert shown.status is ResultStatus.OK, f"reason {shown.reason!r}"
    assert shown.length_mm == pytest.approx(240.6, abs=10.0)  # truth.json: 240.6 x 180.8 x 102.6 mm
    assert st.sequencer.phase is sq.Phase.WAIT_ACK and st.publisher.shown is not None
    assert st.publisher.shown.wire_sequence == shown.sequence

    # One bag at a time: an arrival while the first is held is refused and counted, not queued.
    bus.inject(BagArrived("plc"))
    await rigged.clock.sleep(1.0)
    assert len(bus.results) == 1 and not bus.status.ready  # type: ignore[union-attr]
    assert st.cycle.gate.refused == 1

    bus.inject(ResultAcknowledged(shown.sequence, "plc"))
    await rigged.until("the first acknowledged", lambda: st.cycle.idle)
    bus.inject(BagArrived("plc"))
    await rigged.until("published the second", lambda: len(bus.results) == 2)
    bus.inject(ResultAcknowledged(bus.results[1].sequence, "plc"))
    await rigged.until("acknowledged both", lambda: st.publisher.pending == 0 and not st.sequencer.busy)

    status = st.status()
    assert status["counters"]["arrived"] == 2 and status["counters"]["ok"] == 2
    assert status["last_result"]["sequence"] == 2 and status["unacknowledged"] == 0
    assert set(status["loop"]) == {"lag_ms", "worst_ms", "stalls", "stall_ms"}
    assert status["loop"]["stall_ms"] == 20.0 and st.loop_lag.worst_ms > 0.0, "the loop lag task runs"
    assert [r.sequence for r in st.cycle.reports] == [1, 2]
    rows = sorted(st.journal.db.history(), key=lambda r: r.sequence)
    assert [(r.sequence, r.final, r.acked, r.status) for r in rows] == [
        (1, True, True, "ok"),
        (2, True, True, "ok"),
    ]


async def test_a_bag_outside_execute_is_recorded_failed_and_still_published(rigged: Rigged) -> None:
    st, bus = rigged.station, rigged.bus
    assert st.machine.state is State.STOPPED
    bus.inject(BagArrived("plc"))
    await rigged.until("published a result", lambda: len(bus.results) == 1)
    (shown,) = bus.results
    assert shown.status is ResultStatus.FAILED and shown.reason is ReasonCode.ABORTED
    assert st.cycle.last_result is not None
    assert st.cycle.last_result.message == (
        "bag arrived while the station is in Stopped (Production mode); it was not measured"
    )
    assert not st.rig.homed  # nothing moved
    bus.inject(ResultAcknowledged(shown.sequence, "plc"))
    await rigged.until("cycle done", lambda: not st.sequencer.busy)
    assert st.status()["counters"]["failed"] == 1


async def test_a_latched_fault_aborts_and_clear_needs_its_cause_gone(rigged: Rigged) -> None:
    st, bus = rigged.station, rigged.bus
    await _to_execute(rigged)
    rigged.pins.pin(ESTOP_PIN).drive_high()  # the e-stop chain opens
    await rigged.until_state(State.ABORTED)
    shown = bus.status
    assert shown is not None and shown.fault_code == int(FaultCode.ESTOP_CHAIN_OPEN)
    assert not shown.interlocks["estop"] and not shown.interlocks["motor_ready"]

    rigged.send(Command.CLEAR)  # refused while the chain is still open: Clearing fails back to Aborted
    await rigged.until("back in Aborted", lambda: st.machine.state is State.ABORTED)
    assert st.supervisor.interlock.latched is not None

    rigged.pins.pin(ESTOP_PIN).drive_high()
    rigged.pins.pin(ESTOP_PIN).drive_low()
    await rigged.clock.sleep(0.3)
    rigged.send(Command.CLEAR)
    await rigged.until_state(State.STOPPED)
    assert st.supervisor.interlock.latched is None
    await rigged.until(
        "status without the fault", lambda: bus.status is not None and bus.status.fault_code == 0
    )


async def test_stop_during_a_cycle_ends_the_bag_then_stops_once_it_is_acknowledged(rigged: Rigged) -> None:
    st, bus = rigged.station, rigged.bus
    await _to_execute(rigged)
    rigged.plc["conveyor_running"] = 1  # the PLC never confirms the conveyor stopped
    await rigged.until(
        "the conveyor seen running",
        lambda: not st.supervisor.snapshot()[Permissive.CONVEYOR_STOPPED].holds,
    )
    bus.inject(BagArrived("plc"))
    await rigged.until("waiting for the conveyor", lambda: st.sequencer.phase is sq.Phase.WAIT_CONVEYOR)
    rigged.send(Command.STOP)  # the bag under way ends as the station leaves Execute
    await rigged.until("published", lambda: len(bus.results) == 1)
    (shown,) = bus.results
    assert shown.status is ResultStatus.FAILED and shown.reason is ReasonCode.ABORTED
    assert st.cycle.last_result is not None
    assert st.cycle.last_result.message == "station left Execute (Stopping)"
    await rigged.clock.sleep(1.0)
    assert st.machine.state is State.STOPPING, "Stopping waits for the bag's acknowledgement"
    bus.inject(ResultAcknowledged(shown.sequence, "plc"))
    await rigged.until_state(State.STOPPED)
    db = JournalDb(Path(st.cfg.station.state_dir) / st.cfg.journal.file)
    try:
        (rec,) = db.history()
    finally:
        db.close()
    assert rec.final and rec.acked and rec.reason == "aborted"


async def test_a_bus_that_refuses_the_status_is_asked_again_and_the_station_runs_on(rigged: Rigged) -> None:
    """A display that fails (an OPC UA process that hung, say) must not stop the station: the status
    loop logs it, at most once every 10 s, and shows the status again at the next refresh."""
    import structlog

    from edge.fieldbus.base import FieldbusError, StationStatus

    bus = rigged.bus
    refused: list[StationStatus] = []
    show = bus.set_status

    async def refusing(status: StationStatus) -> None:
        if len(refused) < 3:
            refused.append(status)
            raise FieldbusError("opcua: its process did not answer show_status within 30 s")
        await show(status)

    bus.set_status = refusing  # type: ignore[method-assign]
    with structlog.testing.capture_logs() as logs:
        await _to_execute(rigged)  # every state on the way reached the bus in the end
    assert len(refused) == 3 and rigged.station.failure is None
    lines = [e for e in logs if e["event"] == "status_not_shown"]
    assert len(lines) == 1 and "did not answer show_status" in lines[0]["error"]
