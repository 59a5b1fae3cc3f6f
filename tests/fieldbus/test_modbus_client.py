"""Client mode: back-off on virtual time with a scripted PLC, then a real pymodbus PLC over loopback."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import replace

import pytest
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from edge.fieldbus.base import (
    BagArrived,
    CommandReceived,
    FieldbusError,
    FieldbusEvent,
    PeerHeartbeat,
    PeerSignal,
    ResultAcknowledged,
    StationStatus,
)
from edge.fieldbus.config import ModbusClientSection, ModbusSection
from edge.fieldbus.modbus_client import ModbusClient
from edge.fieldbus.registers import RESULT_BLOCK_COUNT
from edge.packml import Command, State
from tests.fieldbus.helpers import QUALITY, result

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]


class ScriptedPlc:
    """An in-memory PLC: fails the first ``fail_connects`` connects, and drops after ``polls`` polls."""

    def __init__(self, fail_connects: int, drop_after_reads: int | None = None) -> None:
        self.fail_connects = fail_connects
        self.drop_after_reads = drop_after_reads
        self.memory = [0] * 300
        self.reads = 0
        self.connects = 0

    def __call__(self, cfg: ModbusClientSection) -> ScriptedPlc:
        return self

    async def connect(self) -> None:
        self.connects += 1
        if self.connects <= self.fail_connects:
            raise FieldbusError("PLC 127.0.0.1:502: cannot connect")

    async def read_words(self, address: int, count: int) -> list[int]:
        self.reads += 1
        if self.drop_after_reads is not None and self.reads > self.drop_after_reads:
            self.drop_after_reads = None
            raise FieldbusError("PLC 127.0.0.1:502: reading holding failed: connection reset")
        return self.memory[address : address + count]

    async def write_words(self, address: int, values: list[int]) -> None:
        self.memory[address : address + len(values)] = values

    def close(self) -> None:
        pass


class VirtualSleep:
    """Records every requested delay and returns at once (virtual time)."""

    def __init__(self) -> None:
        self.delays: list[float] = []

    async def __call__(self, seconds: float) -> None:
        self.delays.append(seconds)
        await asyncio.sleep(0)


async def _until(cond: Callable[[], bool | Awaitable[bool]], what: str, tries: int = 2000) -> None:
    for _ in range(tries):
        got = cond()
        if isinstance(got, Awaitable):
            got = await got
        if got:
            return
        await asyncio.sleep(0.002)
    raise AssertionError(f"timed out waiting for {what}")


def _cfg(**client: object) -> ModbusSection:
    client_cfg = {"backoff_initial_s": 0.5, "backoff_max_s": 4.0, "poll_interval_s": 0.1, **client}
    return ModbusSection.model_validate({"mode": "client", "heartbeat_period_s": 7.0, "client": client_cfg})


async def test_backoff_doubles_to_the_cap_and_resets_after_success() -> None:
    plc, sleep = ScriptedPlc(fail_connects=5, drop_after_reads=3), VirtualSleep()
    client = ModbusClient(_cfg(), connect=plc, sleep=sleep)
    await client.start(lambda e: None)
    try:
        await _until(lambda: plc.reads >= 6, "polls after the drop")
    finally:
        await client.aclose()
    delays = [d for d in sleep.delays if d != 7.0]  # 7 s is the heartbeat's period
    assert delays[:5] == [0.5, 1.0, 2.0, 4.0, 4.0], "doubling, capped at backoff_max_s"
    assert delays[5:8] == [0.1, 0.1, 0.1], "polling once connected"
    assert delays[8] == 0.5, "back-off restarts from the initial delay after a good connection"
    assert plc.connects == 7


async def test_scripted_plc_handshake_and_commands() -> None:
    plc, sleep = ScriptedPlc(fail_connects=0), VirtualSleep()
    events: list[FieldbusEvent] = []
    client = ModbusClient(_cfg(result_address=10, command_address=200), connect=plc, sleep=sleep)
    await client.start(events.append)
    try:
        await client.show_result(result(1, length_mm=600.0))
        await _until(lambda: plc.memory[10 + 5] == 1, "result 1 in the PLC")
        assert plc.memory[10 + 8] == 6000
        plc.memory[200] = 42  # unknown command: taken and ignored
        plc.memory[201] = 1  # ack
        await _until(lambda: plc.memory[10 + 3] & 0b100 == 0, "valid cleared")
        plc.memory[200] = int(Command.RESET)
        await _until(lambda: plc.memory[200] == 0, "command taken")
        plc.memory[200] = 100
        await _until(lambda: plc.memory[200] == 0, "trigger taken")
    finally:
        await client.aclose()
    assert [e for e in events if not isinstance(e, PeerHeartbeat | PeerSignal)] == [
        ResultAcknowledged(1, "modbus-client"),
        CommandReceived(Command.RESET, "modbus-client"),
        BagArrived("modbus-client"),
    ]
    # The conveyor word (command block + 3) is refreshed on every poll, not only when it changes.
    assert sum(e == PeerSignal("conveyor_running", 0, "modbus-client") for e in events) >= 3


async def test_conveyor_word_refreshes_each_poll_and_bad_values_are_not_trusted() -> None:
    plc, sleep = ScriptedPlc(fail_connects=0), VirtualSleep()
    events: list[FieldbusEvent] = []
    client = ModbusClient(_cfg(command_address=200), connect=plc, sleep=sleep)
    await client.start(events.append)
    try:
        plc.memory[203] = 1
        await _until(lambda: PeerSignal("conveyor_running", 1, "modbus-client") in events, "running")
        plc.memory[203] = 7  # garbage: not 0/1, so the value is not refreshed and goes stale
        n = plc.reads
        await _until(lambda: plc.reads >= n + 3, "polls with a bad conveyor word")
        tail = len(events)
        n = plc.reads
        await _until(lambda: plc.reads >= n + 3, "more polls")
    finally:
        await client.aclose()
    assert not [e for e in events[tail:] if isinstance(e, PeerSignal)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _plc_server(port: int) -> ModbusTcpServer:
    dev = SimDevice(id=1, simdata=[SimData(0, count=300, values=0, datatype=DataType.REGISTERS)])
    server = ModbusTcpServer(dev, address=("127.0.0.1", port))
    await server.serve_forever(background=True)
    return server


@pytest.fixture
async def plc_port() -> AsyncIterator[int]:
    port = _free_port()
    server = await _plc_server(port)
    yield port
    await server.shutdown()


async def test_against_real_pymodbus_plc_over_loopback(plc_port: int) -> None:
    events: list[FieldbusEvent] = []
    client_cfg = {"plc_port": plc_port, "result_address": 20, "command_address": 120, "poll_interval_s": 0.01}
    cfg = ModbusSection.model_validate(
        {"mode": "client", "word_order": "CDAB", "heartbeat_period_s": 60, "client": client_cfg}
    )
    client = ModbusClient(cfg)
    program = AsyncModbusTcpClient("127.0.0.1", port=plc_port, retries=0, reconnect_delay=0, timeout=2)
    assert await program.connect()

    async def plc(address: int, count: int = 1) -> list[int]:
        return list((await program.read_holding_registers(address, count=count)).registers)

    async def seq_is(n: int) -> bool:
        return (await plc(25))[0] == n

    await client.start(events.append)
    try:
        await client.show_status(StationStatus(state=State.IDLE, ready=True))
        await client.show_result(result(1, length_mm=612.5, quality=QUALITY))
        await client.show_result(result(2, length_mm=500.0))
        await _until(lambda: seq_is(1), "result 1 in the PLC")
        words = await plc(20, 21)
        assert words[1] == State.IDLE and words[3] & 0b101 == 0b101
        assert words[8] == 6125
        assert [words[12], words[11]] == [0x4419, 0x2000], "612.5 as float32, CDAB: low word first"
        # The whole block, quality registers included, landed at result_address in the one write.
        block = await plc(20, RESULT_BLOCK_COUNT)
        assert block[:21] == words and block[21:27] == [12, 8, 35, 1, 1, 2]
        await program.write_register(121, 1)  # the PLC acks 1
        await _until(lambda: seq_is(2), "result 2 after the ack")
        await program.write_register(120, int(Command.STOP))
        await _until(lambda: any(isinstance(e, CommandReceived) for e in events), "the command")
        assert (await plc(120))[0] == 0, "command taken"
    finally:
        await client.aclose()
        program.close()
    assert CommandReceived(Command.STOP, "modbus-client") in events
    assert ResultAcknowledged(1, "modbus-client") in events


async def test_pymodbus_connection_wraps_refusals_and_unreachable_plcs(plc_port: int) -> None:
    from edge.fieldbus.modbus_client import PymodbusConnection

    conn = PymodbusConnection(ModbusClientSection(plc_port=plc_port, timeout_s=1))
    await conn.connect()
    try:
        assert await conn.read_words(0, 3) == [0, 0, 0]
        with pytest.raises(FieldbusError, match=rf"PLC 127.0.0.1:{plc_port}: reading holding 299\+5 refused"):
            await conn.read_words(299, 5)
        with pytest.raises(FieldbusError, match=r"writing holding 298\+4 refused with exception"):
            await conn.write_words(298, [1, 2, 3, 4])
    finally:
        conn.close()
    dead = PymodbusConnection(ModbusClientSection(plc_port=_free_port(), timeout_s=0.5))
    with pytest.raises(FieldbusError, match="cannot connect"):
        await dead.connect()
    dead.close()


async def test_client_mode_takes_the_tracking_id_and_reports_an_unknown_command() -> None:
    plc, sleep = ScriptedPlc(fail_connects=0), VirtualSleep()
    events: list[FieldbusEvent] = []
    client = ModbusClient(_cfg(result_address=10, command_address=200), connect=plc, sleep=sleep)
    await client.start(events.append)
    try:
        plc.memory[204:206] = [0x0001, 0x2345]  # tracking ID 0x00012345, high word first (ABCD)
        plc.memory[200] = 100
        await _until(lambda: plc.memory[200] == 0, "trigger taken")
        assert plc.memory[204:206] == [0, 0], "the ID is taken with the trigger"
        plc.memory[200] = 42  # not a command: taken, and the verdict is in the result block
        await _until(lambda: plc.memory[10 + 32 : 10 + 36] == [1, 42, 2, 1], "feedback in the PLC")
        await client.show_result(replace(result(1), tracking_id=0x00012345))
        await _until(lambda: plc.memory[10 + 27 : 10 + 29] == [0x0001, 0x2345], "tracking ID in the PLC")
    finally:
        await client.aclose()
    assert [e for e in events if isinstance(e, BagArrived)] == [BagArrived("modbus-client", 0x00012345)]
