"""Telling results apart over loopback: the PLC's tracking ID, the result's timestamp and clock
flags, the clock-synced status bit, and feedback for commands."""

from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import replace
from datetime import UTC, datetime

import pytest
from pymodbus.client import AsyncModbusTcpClient

from edge.clock import FixedClockSync
from edge.fieldbus.base import BagArrived, CommandOutcome, CommandReceived, FieldbusEvent, StationStatus
from edge.fieldbus.config import ModbusSection
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.registers import BY_NAME, RESULT_BLOCK_COUNT, StatusBit, value_from_words, words_from_32
from edge.packml import Command, CommandRefusal, State
from tests.fieldbus.helpers import Ticks, result

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]

TRACK = BY_NAME["plc_tracking_id"].address
STAMP = datetime(2026, 12, 21, 19, 0, 5, tzinfo=UTC)


class Served:
    def __init__(self, server: ModbusServer, events: list[FieldbusEvent], sync: FixedClockSync, ticks: Ticks):
        self.server, self.events, self.sync, self.ticks = server, events, sync, ticks


@pytest.fixture
async def served() -> AsyncIterator[Served]:
    events: list[FieldbusEvent] = []
    sync, ticks = FixedClockSync(False), Ticks()
    server = ModbusServer(ModbusSection(port=0), sleep=ticks, clock_sync=sync)
    await server.start(events.append)
    yield Served(server, events, sync, ticks)
    await server.aclose()


async def _client(port: int) -> AsyncModbusTcpClient:
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0, reconnect_delay=0)
    assert await client.connect()
    return client


async def _block(plc: AsyncModbusTcpClient) -> list[int]:
    rr = await plc.read_holding_registers(0, count=RESULT_BLOCK_COUNT)
    assert not rr.isError()
    return list(rr.registers)


async def test_tracking_id_goes_in_with_the_trigger_and_reads_back_zero(served: Served) -> None:
    plc = await _client(served.server.port)
    try:
        # ID then trigger in two requests...
        await plc.write_registers(TRACK, words_from_32(4_000_000_123, "uint32", "ABCD"))
        await plc.write_register(BY_NAME["command"].address, 100)
        assert (await plc.read_holding_registers(TRACK, count=2)).registers == [0, 0], (
            "taken with the trigger"
        )
        # ... or in one FC16 over the whole command block (ack, heartbeat, conveyor as the PLC has them).
        await plc.write_registers(100, [100, 0, 9, 0, *words_from_32(4711, "uint32", "ABCD")])
        # The coil trigger takes the ID too; a trigger without one carries 0.
        await plc.write_registers(TRACK, [0, 77])
        await plc.write_coil(BY_NAME["bag_arrived"].address, True)
        await plc.write_register(100, 100)
        arrivals = [e for e in served.events if isinstance(e, BagArrived)]
        assert arrivals == [
            BagArrived("modbus", 4_000_000_123), BagArrived("modbus", 4711), BagArrived("modbus", 77),
            BagArrived("modbus", 0),
        ]  # fmt: skip
    finally:
        plc.close()


async def test_result_carries_tracking_id_timestamp_and_clock_flags(served: Served) -> None:
    plc = await _client(served.server.port)
    try:
        await served.server.show_result(
            replace(result(1), tracking_id=4711, timestamp=STAMP, clock_synced=False)
        )
        regs = await _block(plc)
        assert value_from_words(regs[27:29], "uint32", "ABCD") == 4711
        assert value_from_words(regs[29:31], "uint32", "ABCD") == int(STAMP.timestamp()) == 1797879605
        assert regs[31] == 0b01, "clock_unsynced"
        await plc.write_register(101, 1)
        await served.server.show_result(replace(result(2), clock_synced=True))
        regs = await _block(plc)
        assert (value_from_words(regs[27:29], "uint32", "ABCD"), regs[31]) == (0, 0)
        await plc.write_register(101, 2)
        await served.server.show_result(result(3))  # journalled before schema 4: not known
        assert (await _block(plc))[31] == 0b10, "clock_sync_unknown"
    finally:
        plc.close()


async def test_clock_synced_status_bit_follows_the_sync_source(served: Served) -> None:
    plc = await _client(served.server.port)
    bit = 1 << StatusBit.CLOCK_SYNCED
    try:
        assert (await _block(plc))[3] & bit == 0
        assert (await plc.read_discrete_inputs(StatusBit.CLOCK_SYNCED, count=1)).bits[0] is False
        served.sync.value = True
        await served.ticks.tick()  # the heartbeat asks the sync source again
        assert (await _block(plc))[3] & bit == bit
        assert (await plc.read_discrete_inputs(StatusBit.CLOCK_SYNCED, count=1)).bits[0] is True
        # Showing a new status keeps the bit (it is the link's, not the controller's).
        await served.server.show_status(StationStatus(state=State.IDLE))
        assert (await _block(plc))[3] & bit == bit
    finally:
        plc.close()


async def test_an_unknown_command_value_is_refused_and_reported_in_registers(served: Served) -> None:
    plc = await _client(served.server.port)
    try:
        rr = await plc.write_register(100, 42)
        assert rr.isError() and rr.exception_code == 0x03
        regs = await _block(plc)
        assert regs[32:36] == [1, 42, 2, int(CommandRefusal.UNKNOWN_COMMAND)]
        assert not [e for e in served.events if isinstance(e, CommandReceived)]
    finally:
        plc.close()


async def test_the_controllers_verdict_on_a_command_reaches_the_registers(served: Served) -> None:
    plc = await _client(served.server.port)
    try:
        await plc.write_register(100, int(Command.START))
        assert [e for e in served.events if isinstance(e, CommandReceived)] == [
            CommandReceived(Command.START, "modbus")
        ]
        refused = CommandOutcome(1, int(Command.START), CommandRefusal.NOT_IN_STATE, "modbus")
        await served.server.show_status(StationStatus(state=State.ABORTED, last_command=refused))
        assert (await _block(plc))[32:36] == [1, 2, 2, 3]
        # The same verdict shown again (a status refresh) is not a new command.
        await served.server.show_status(
            StationStatus(state=State.ABORTED, fault_code=201, last_command=refused)
        )
        assert (await _block(plc))[32:36] == [1, 2, 2, 3]
        # A second, identical refusal is told apart by the count; an accepted one reads 1 / 0.
        again = replace(refused, serial=2)
        await served.server.show_status(StationStatus(state=State.ABORTED, last_command=again))
        assert (await _block(plc))[32:36] == [2, 2, 2, 3]
        clear = CommandOutcome(3, int(Command.CLEAR), CommandRefusal.NONE, "modbus")
        await served.server.show_status(StationStatus(state=State.CLEARING, last_command=clear))
        assert (await _block(plc))[32:36] == [3, 9, 1, 0]
    finally:
        plc.close()
