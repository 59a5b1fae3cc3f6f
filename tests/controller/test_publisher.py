"""The result publisher: one journalled result shown at a time, oldest unacknowledged first, and
the unacknowledged ones shown again after a restart; the status the buses show."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from edge.clock import VirtualClock
from edge.controller.errors import StationError
from edge.controller.journal import Journal, JournalDb, wire_sequence
from edge.controller.publisher import ResultPublisher, bus_status, to_result
from edge.fieldbus.base import FieldbusError, Result, ResultAcknowledged
from edge.fieldbus.sim import MemoryFieldbus
from edge.packml import State, UnitMode
from edge.results import BagResult, ReasonCode, ResultStatus
from edge.safety.interlock import Permissive
from edge.safety.supervisor import SafetyStatus

OK = BagResult(
    ResultStatus.OK, length_mm=300.0, width_mm=200.0, height_mm=100.0, volume_l=6.0, cycle_time_ms=9000
)


async def _publisher(tmp_path: Path) -> tuple[Journal, MemoryFieldbus, ResultPublisher, asyncio.Task[None]]:
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.open()
    bus = MemoryFieldbus()
    pub = ResultPublisher(journal, bus, VirtualClock())
    await pub.load()
    return journal, bus, pub, asyncio.ensure_future(pub.run())


async def _settle() -> None:
    for _ in range(50):
        await asyncio.sleep(0)
    await asyncio.sleep(0.05)


@pytest.mark.anyio
async def test_unacknowledged_results_are_published_again_in_order_after_a_restart(tmp_path: Path) -> None:
    # Run 1: three results journalled; the PLC acknowledges only the first before the crash.
    db = JournalDb(tmp_path / "j.sqlite3")
    seqs = [db.record_arrival() for _ in range(3)]
    for s in seqs:
        db.finalise(s, OK)
    db.mark_acked(seqs[0])
    db._db.close()

    journal, bus, pub, task = await _publisher(tmp_path)
    try:
        await _settle()
        assert [r.sequence for r in bus.results] == [seqs[1]]  # one shown at a time, oldest first
        bus.inject(ResultAcknowledged(wire_sequence(seqs[1]), "test"))
        pub.ack(wire_sequence(seqs[1]))
        await _settle()
        assert [r.sequence for r in bus.results] == [seqs[1], seqs[2]]
        bus.inject(ResultAcknowledged(wire_sequence(seqs[2]), "test"))
        pub.ack(wire_sequence(seqs[2]))
        await _settle()
        assert await journal.unacked() == [] and pub.pending == 0
        records = await journal.history()
        assert all(r.published_at and r.acked for r in records[1:])
    finally:
        task.cancel()
        await journal.aclose()


@pytest.mark.anyio
async def test_a_crash_between_journal_and_publish_still_publishes_the_result(tmp_path: Path) -> None:
    db = JournalDb(tmp_path / "j.sqlite3")
    s = db.record_arrival()
    db.finalise(s, BagResult(ResultStatus.REJECTED, ReasonCode.BAG_PARTIAL, "cut off at the image edge"))
    db._db.close()  # died before the publisher saw it

    journal, bus, pub, task = await _publisher(tmp_path)
    try:
        await _settle()
        assert len(bus.results) == 1
        shown = bus.results[0]
        assert (
            shown.sequence == s
            and shown.status is ResultStatus.REJECTED
            and shown.reason is ReasonCode.BAG_PARTIAL
        )
        assert (await journal.get(s)).published_at is not None  # type: ignore[union-attr]
        pub.ack(12345)  # a stale ack changes nothing
        await _settle()
        assert pub.pending == 1
    finally:
        task.cancel()
        await journal.aclose()


@pytest.mark.anyio
async def test_only_a_final_record_can_be_published(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.open()
    try:
        pub = ResultPublisher(journal, MemoryFieldbus(), VirtualClock())
        s = await journal.record_arrival("test")
        with pytest.raises(
            StationError, match=rf"^sequence {s} is not final in the journal; it cannot be published$"
        ):
            await pub.enqueue(s)
        assert pub.pending == 0
    finally:
        await journal.aclose()


def test_a_failed_record_is_shown_with_its_reason_and_no_dimensions(tmp_path: Path) -> None:
    db = JournalDb(tmp_path / "j.sqlite3")
    s = db.record_arrival("test")
    rec = db.finalise(
        s, BagResult(ResultStatus.FAILED, ReasonCode.CAMERA_TIMEOUT, "no frame", cycle_time_ms=1234)
    )
    db.close()
    shown = to_result(rec)
    assert (shown.sequence, shown.status, shown.reason) == (
        wire_sequence(s),
        ResultStatus.FAILED,
        ReasonCode.CAMERA_TIMEOUT,
    )
    assert (shown.length_mm, shown.width_mm, shown.height_mm, shown.cycle_time_ms) == (0.0, 0.0, 0.0, 1234)


class _Axis:
    def __init__(self, fault: object = None) -> None:
        self.fault = fault


class _Rail(_Axis):
    position_deg = float("nan")


class _Rig:
    def __init__(self, homed: bool) -> None:
        self.rail = _Rail()
        self.axes = (self.rail,)
        self.homed = homed


def test_the_bus_status_is_ready_only_in_execute_with_no_bag_under_way() -> None:
    sup = SafetyStatus(permitted=False, missing=((Permissive.GUARD_CLOSED, "open"),), latched=None)
    rig = _Rig(homed=True)
    shown = bus_status(State.EXECUTE, UnitMode.PRODUCTION, sup, rig, busy=False, idle=True)  # type: ignore[arg-type]
    assert shown.ready and not shown.busy and shown.fault_code == 0 and shown.fault_text == ""
    assert shown.interlocks == {"estop": True, "guard": False, "motor_ready": True}
    assert shown.permissives == {p.value: p is not Permissive.GUARD_CLOSED for p in Permissive}, "all six"
    assert shown.rig_angle_deg == 0.0  # an unknown angle reads as 0 on the buses
    busy = bus_status(State.EXECUTE, UnitMode.PRODUCTION, sup, rig, busy=True, idle=False)  # type: ignore[arg-type]
    assert not busy.ready and busy.busy
    held = bus_status(State.HELD, UnitMode.PRODUCTION, sup, rig, busy=False, idle=True)  # type: ignore[arg-type]
    assert not held.ready


class _RefusingOnce(MemoryFieldbus):
    """A fieldbus whose first publish fails, as a Modbus link that is down for a moment."""

    def __init__(self) -> None:
        super().__init__()
        self.refused = 0

    async def publish_result(self, result: Result) -> None:
        if not self.refused:
            self.refused += 1
            raise FieldbusError("link down")
        await super().publish_result(result)


@pytest.mark.anyio
async def test_the_handshake_decides_and_an_ack_before_the_result_is_on_the_bus_changes_nothing(
    tmp_path: Path,
) -> None:
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.open()
    bus = _RefusingOnce()
    pub = ResultPublisher(journal, bus, VirtualClock(), retry_s=0.5)
    first, second = await journal.record_arrival(), await journal.record_arrival()
    for s in (first, second):
        await journal.finalise(s, OK)
        await pub.enqueue(s)
    pub.ack(wire_sequence(first))  # not on the bus yet (the link refused it): the PLC cannot have seen it
    task = asyncio.ensure_future(pub.run())
    try:
        await _settle()
        assert bus.refused == 1 and [r.sequence for r in bus.results] == [wire_sequence(first)]
        assert pub.shown is not None and pub.shown.sequence == first and pub.pending == 2
        pub.ack(wire_sequence(second))  # not the shown one: the handshake ignores it
        await _settle()
        assert pub.pending == 2 and not (await journal.get(first)).acked  # type: ignore[union-attr]
        pub.ack(wire_sequence(first))
        await pub.wait_acked(first)
        await _settle()
        assert [r.sequence for r in bus.results] == [wire_sequence(first), wire_sequence(second)]
        assert (await journal.get(first)).acked and pub.pending == 1  # type: ignore[union-attr]
    finally:
        task.cancel()
        await journal.aclose()


class _SlowSecondEndpoint(MemoryFieldbus):
    """Shows the result at once (Modbus), then takes a while on a second endpoint (OPC UA on its own
    thread), as the hub does; ``fail_after`` makes that second endpoint refuse it."""

    def __init__(self, fail_after: bool = False) -> None:
        super().__init__()
        self.fail_after = fail_after
        self.slow = asyncio.Event()

    async def publish_result(self, result: Result) -> None:
        await super().publish_result(result)
        self.slow.set()
        await asyncio.sleep(0.05)
        self.slow.clear()
        if self.fail_after:
            raise FieldbusError("opcua: not started")


@pytest.mark.anyio
@pytest.mark.parametrize("fail_after", [False, True])
async def test_an_ack_while_a_slower_endpoint_still_shows_the_result_counts(
    tmp_path: Path, fail_after: bool
) -> None:
    """CI hung on it: the PLC acked on Modbus while the hub still wrote OPC UA, the ack was dropped
    as "no result waits for one", and the PLC, having acked, waited for the next result for ever."""
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.open()
    bus = _SlowSecondEndpoint(fail_after)
    pub = ResultPublisher(journal, bus, VirtualClock(), retry_s=0.5)
    first, second = await journal.record_arrival(), await journal.record_arrival()
    for s in (first, second):
        await journal.finalise(s, OK)
        await pub.enqueue(s)
    task = asyncio.ensure_future(pub.run())
    try:
        await bus.slow.wait()  # shown on the first endpoint, the second still at work
        pub.ack(wire_sequence(first))
        await asyncio.wait_for(pub.wait_acked(first), 5)
        await _settle()
        assert (await journal.get(first)).acked  # type: ignore[union-attr]
        assert (await journal.get(first)).published_at  # type: ignore[union-attr]
        assert [r.sequence for r in bus.results][:2] == [wire_sequence(first), wire_sequence(second)]
    finally:
        task.cancel()
        await journal.aclose()
