"""An ack is durable before result valid drops (issue 18 item 4): the PLC over loopback (pymodbus),
the real Modbus server behind the hub, the real publisher and a real SQLite journal whose ack commit
the test holds back."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient

from edge.clock import VirtualClock
from edge.controller.journal import Journal
from edge.controller.publisher import ResultPublisher
from edge.fieldbus.base import FieldbusHub, ResultAcknowledged
from edge.fieldbus.config import ModbusSection
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.registers import BY_NAME, StatusBit
from edge.results import BagResult, ResultStatus
from tests.fieldbus.test_modbus_server import Never

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]

OK = BagResult(ResultStatus.OK, length_mm=300.0, width_mm=200.0, height_mm=100.0, cycle_time_ms=9000)


class GatedJournal(Journal):
    """A real journal whose `mark_acked` waits for the test to open the gate (a slow SD card)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.gate = asyncio.Event()
        self.gate.set()

    async def mark_acked(self, sequence: int) -> bool:
        await self.gate.wait()
        return await super().mark_acked(sequence)


class Line:
    """The station's side: hub, publisher, and the events task routing acks to the publisher."""

    def __init__(self, journal: Journal) -> None:
        self.journal = journal
        self.server = ModbusServer(ModbusSection(port=0), sleep=Never())
        self.hub = FieldbusHub([self.server])
        self.publisher = ResultPublisher(journal, self.hub, VirtualClock())
        self._tasks: list[asyncio.Task[None]] = []

    async def start(self) -> None:
        await self.journal.open()
        await self.hub.start()
        await self.publisher.load()
        self._tasks = [asyncio.ensure_future(self.publisher.run()), asyncio.ensure_future(self._events())]

    async def _events(self) -> None:
        async for event in self.hub.events():
            if isinstance(event, ResultAcknowledged):
                self.publisher.ack(event.sequence)

    async def crash(self) -> None:
        """Stop without any orderly shutdown: tasks gone, the journal's handle dropped."""
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await self.hub.aclose()
        await self.journal.aclose()


@contextlib.asynccontextmanager
async def _plc(port: int) -> AsyncIterator[AsyncModbusTcpClient]:
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0, reconnect_delay=0)
    assert await client.connect()
    try:
        yield client
    finally:
        client.close()


async def _shown(plc: AsyncModbusTcpClient) -> tuple[bool, int]:
    rr = await plc.read_holding_registers(0, count=6)
    assert not rr.isError()
    bits, seq = rr.registers[BY_NAME["status_bits"].address], rr.registers[BY_NAME["sequence"].address]
    return bool(bits >> StatusBit.RESULT_VALID & 1), seq


async def _until(plc: AsyncModbusTcpClient, want: tuple[bool, int]) -> None:
    for _ in range(200):
        if await _shown(plc) == want:
            return
        await asyncio.sleep(0.02)
    raise AssertionError(f"never saw {want}, last {await _shown(plc)}")


async def _line_showing_one(tmp_path: Path) -> tuple[Line, GatedJournal, int]:
    """A started line with one final result enqueued (shown to the PLC once the publisher runs)."""
    journal = GatedJournal(tmp_path / "j.sqlite3")
    line = Line(journal)
    await line.start()
    seq = await journal.record_arrival("test")
    await journal.finalise(seq, OK)
    await line.publisher.enqueue(seq)
    return line, journal, seq


async def test_result_valid_stays_set_until_the_ack_is_committed(tmp_path: Path) -> None:
    line, journal, seq = await _line_showing_one(tmp_path)
    try:
        async with _plc(line.server.port) as plc:
            await _until(plc, (True, seq))
            journal.gate.clear()  # the commit of the ack is slow
            assert not (await plc.write_register(BY_NAME["ack_sequence"].address, seq)).isError()
            await asyncio.sleep(0.3)
            assert await _shown(plc) == (True, seq)  # acked, not yet durable: still shown
            rec = await journal.get(seq)
            assert rec is not None and rec.acked_at is None
            journal.gate.set()
            await _until(plc, (False, seq))
            rec = await journal.get(seq)
            assert rec is not None and rec.acked_at is not None  # durable before valid dropped
    finally:
        await line.crash()


async def test_after_a_crash_just_after_the_ack_the_sequence_is_not_shown_again(tmp_path: Path) -> None:
    line, _journal, seq = await _line_showing_one(tmp_path)
    async with _plc(line.server.port) as plc:
        await _until(plc, (True, seq))
        assert not (await plc.write_register(BY_NAME["ack_sequence"].address, seq)).isError()
        await _until(plc, (False, seq))  # the PLC saw the valid bit drop...
    await line.crash()  # ...and the station died at once

    again = Line(Journal(tmp_path / "j.sqlite3"))
    await again.start()
    try:
        assert again.publisher.republished == 0
        async with _plc(again.server.port) as plc:
            await asyncio.sleep(0.2)
            assert await _shown(plc) == (False, 0)  # nothing shown again
    finally:
        await again.crash()


async def test_a_crash_before_the_ack_is_committed_shows_the_same_sequence_again(tmp_path: Path) -> None:
    """The other side of the rule: the PLC's ack did not reach the journal, so after the restart the
    same sequence is shown again; the PLC takes a sequence it has already consumed as a repeat."""
    line, journal, seq = await _line_showing_one(tmp_path)
    async with _plc(line.server.port) as plc:
        await _until(plc, (True, seq))
        journal.gate.clear()
        assert not (await plc.write_register(BY_NAME["ack_sequence"].address, seq)).isError()
        await asyncio.sleep(0.2)
        assert await _shown(plc) == (True, seq)
    await line.crash()

    again = Line(Journal(tmp_path / "j.sqlite3"))
    await again.start()
    try:
        assert again.publisher.republished == 1
        async with _plc(again.server.port) as plc:
            await _until(plc, (True, seq))
    finally:
        await again.crash()
