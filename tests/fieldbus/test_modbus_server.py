"""The Modbus server over real loopback sockets, with pymodbus as the PLC and raw sockets as the vandal."""

from __future__ import annotations

import asyncio
import contextlib
import struct
import time
from collections.abc import AsyncIterator

import pytest
from pymodbus.client import AsyncModbusTcpClient

from edge.fieldbus.base import (
    BagArrived,
    CommandReceived,
    FieldbusEvent,
    PeerHeartbeat,
    PeerSignal,
    ResultAcknowledged,
    StationStatus,
)
from edge.fieldbus.config import ModbusSection
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.registers import RESULT_BLOCK_COUNT, RESULT_BLOCK_START, value_from_words
from edge.packml import Command, State
from tests.fieldbus.helpers import QUALITY, result

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]


class Never:
    """An injected sleep that never returns: the heartbeat stays put unless a test ticks it."""

    async def __call__(self, seconds: float) -> None:
        await asyncio.Event().wait()


async def _server(events: list[FieldbusEvent], **overrides: object) -> ModbusServer:
    cfg = ModbusSection(port=0, **overrides)  # type: ignore[arg-type]
    server = ModbusServer(cfg, sleep=Never())
    await server.start(events.append)
    return server


async def _client(port: int) -> AsyncModbusTcpClient:
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0, reconnect_delay=0)
    assert await client.connect()
    return client


@pytest.fixture
async def served() -> AsyncIterator[tuple[ModbusServer, list[FieldbusEvent]]]:
    events: list[FieldbusEvent] = []
    server = await _server(events)
    yield server, events
    await server.aclose()


async def test_plc_reads_result_and_handshake_over_loopback(
    served: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, events = served
    plc = await _client(server.port)
    try:
        await server.show_status(StationStatus(state=State.EXECUTE, busy=True))
        await server.show_result(result(1, length_mm=612.3))
        await server.show_result(result(2, length_mm=500.0))
        rr = await plc.read_holding_registers(0, count=21)
        assert not rr.isError()
        regs = rr.registers
        assert regs[1] == State.EXECUTE
        assert regs[3] & 0b100, "result valid"
        assert (regs[5], regs[8]) == (1, 6123)
        assert value_from_words(regs[11:13], "float32", "ABCD") == pytest.approx(612.3, abs=1e-3)
        # A wrong ack changes nothing; the right one shows the queued result.
        assert not (await plc.write_register(101, 2)).isError()
        assert (await plc.read_holding_registers(5, count=1)).registers == [1]
        await plc.write_register(101, 1)
        regs = (await plc.read_holding_registers(0, count=21)).registers
        assert (regs[5], regs[8], regs[3] & 0b100) == (2, 5000, 0b100)
        await plc.write_register(101, 2)
        regs = (await plc.read_holding_registers(0, count=21)).registers
        assert regs[3] & 0b100 == 0, "valid clears after the last ack"
        assert regs[5] == 2, "values stay readable"
        assert [e for e in events if isinstance(e, ResultAcknowledged)] == [
            ResultAcknowledged(1, "modbus"),
            ResultAcknowledged(2, "modbus"),
        ]
    finally:
        plc.close()


async def test_plc_reads_uncertainty_and_evidence_with_the_result_in_one_request(
    served: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, _ = served
    plc = await _client(server.port)
    try:
        await server.show_result(result(1, length_mm=612.3, quality=QUALITY))
        rr = await plc.read_holding_registers(RESULT_BLOCK_START, count=RESULT_BLOCK_COUNT)
        assert not rr.isError()
        regs = rr.registers
        assert (regs[5], regs[8]) == (1, 6123)
        assert regs[21:27] == [12, 8, 35, 1, 1, 2]  # L/W/H sigma in 0.1 mm; seen_face, seen_face, free_space
        # A PLC programmed for the old 0..20 block reads exactly what it read before.
        assert (await plc.read_holding_registers(0, count=21)).registers == regs[:21]
        # The next result has no quality: its sigma and evidence registers read 0, not the last ones.
        await plc.write_register(101, 1)
        await server.show_result(result(2, length_mm=500.0))
        regs = (await plc.read_holding_registers(RESULT_BLOCK_START, count=RESULT_BLOCK_COUNT)).registers
        assert (regs[5], regs[21:27]) == (2, [0] * 6)
    finally:
        plc.close()


async def test_commands_trigger_and_plc_heartbeat_become_events(
    served: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, events = served
    plc = await _client(server.port)
    try:
        await plc.write_register(100, int(Command.START))
        assert (await plc.read_holding_registers(100, count=1)).registers == [0], "command reads back 0"
        await plc.write_register(100, 100)
        await plc.write_coil(0, True)
        assert (await plc.read_coils(0, count=1)).bits[0] is False
        await plc.write_register(102, 41)
        await plc.write_register(102, 41)
        await plc.write_register(102, 42)
        rr = await plc.write_register(100, 77)
        assert rr.isError() and rr.exception_code == 3
    finally:
        plc.close()
    assert events == [
        CommandReceived(Command.START, "modbus"),
        BagArrived("modbus"),
        BagArrived("modbus"),
        PeerHeartbeat(41, "modbus"),
        PeerHeartbeat(42, "modbus"),
    ]


async def test_heartbeat_and_conveyor_in_one_write_and_bad_conveyor_values_refused(
    served: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, events = served
    plc = await _client(server.port)
    try:
        assert not (await plc.write_registers(102, [7, 1])).isError()
        assert not (await plc.write_registers(102, [8, 1])).isError()
        assert not (await plc.write_registers(102, [9, 0])).isError()
        # 2 is neither stopped nor running: exception 03, and neither register changes.
        rr = await plc.write_registers(102, [10, 2])
        assert rr.isError() and rr.exception_code == 3
        assert (await plc.read_holding_registers(102, count=2)).registers == [9, 0]
    finally:
        plc.close()
    assert events == [
        PeerHeartbeat(7, "modbus"),
        PeerSignal("conveyor_running", 1, "modbus"),
        PeerHeartbeat(8, "modbus"),
        PeerSignal("conveyor_running", 1, "modbus"),  # every write refreshes, not only a change
        PeerHeartbeat(9, "modbus"),
        PeerSignal("conveyor_running", 0, "modbus"),
    ]


async def test_write_to_read_only_is_exception_02_and_unknown_fc_is_01(
    served: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, _ = served
    await server.show_result(result(4))
    plc = await _client(server.port)
    try:
        before = (await plc.read_holding_registers(0, count=21)).registers
        rr = await plc.write_registers(5, [9, 9])
        assert rr.isError() and rr.exception_code == 2
        rr = await plc.write_register(0, 1)
        assert rr.isError() and rr.exception_code == 2
        rr = await plc.read_holding_registers(0, count=21)
        assert rr.registers == before
        # FC 8 (diagnostics) is not supported: exception 01.
        rr = await plc.diag_query_data(b"\x12\x34")
        assert rr.isError() and rr.exception_code == 1
    finally:
        plc.close()


async def _raw_exchange(port: int, payload: bytes) -> bytes:
    """Send bytes on a fresh connection and return everything until the server closes it (a reset,
    which the kernel sends when the server closes with our bytes unread, counts as closed)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        writer.write(payload)
        await writer.drain()
        return await asyncio.wait_for(reader.read(), 5)
    except ConnectionResetError:
        return b""
    finally:
        writer.close()


@pytest.mark.parametrize(
    "payload",
    [
        struct.pack(">HHHB", 1, 7, 6, 1) + bytes([3, 0, 0, 0, 1]),  # protocol id 7
        struct.pack(">HHHB", 1, 0, 1, 1),  # MBAP length too small
        struct.pack(">HHHB", 1, 0, 2000, 1) + b"\x03" * 300,  # oversize
        struct.pack(">HHHB", 1, 0, 3, 1) + bytes([3, 0]),  # truncated PDU inside a complete frame
        b"GET / HTTP/1.1\r\nHost: plc\r\n\r\n",  # garbage
    ],
    ids=["protocol-id", "short-length", "oversize", "truncated-pdu", "garbage"],
)
async def test_malformed_frame_drops_only_that_connection(
    served: tuple[ModbusServer, list[FieldbusEvent]], payload: bytes
) -> None:
    server, _ = served
    await server.show_result(result(11))
    plc = await _client(server.port)
    try:
        assert (await plc.read_holding_registers(5, count=1)).registers == [11]
        assert await _raw_exchange(server.port, payload) == b"", "server closes without answering"
        assert (await plc.read_holding_registers(5, count=1)).registers == [11], "other client carries on"
    finally:
        plc.close()


async def test_valid_raw_frame_gets_echoed_transaction_id(
    served: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, _ = served
    reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
    try:
        writer.write(struct.pack(">HHHB", 0xBEEF, 0, 6, 1) + bytes([3, 0, 1, 0, 1]))
        resp = await asyncio.wait_for(reader.readexactly(11), 5)
        assert resp == struct.pack(">HHHB", 0xBEEF, 0, 5, 1) + bytes([3, 2, 0, int(State.STOPPED)])
    finally:
        writer.close()


async def test_allow_list_refuses_other_addresses() -> None:
    events: list[FieldbusEvent] = []
    server = await _server(events, allow_clients=["10.0.0.0/8"], write_clients=["10.0.0.1/32"])
    try:
        assert (
            await _raw_exchange(server.port, struct.pack(">HHHB", 1, 0, 6, 1) + bytes([3, 0, 0, 0, 1])) == b""
        )
    finally:
        await server.aclose()


async def test_connection_limit_evicts_the_idlest_client_for_a_newcomer() -> None:
    events: list[FieldbusEvent] = []
    server = await _server(events, max_connections=2)
    a, b = await _client(server.port), await _client(server.port)
    try:
        assert not (await a.read_holding_registers(0, count=1)).isError()
        await asyncio.sleep(0.05)
        assert not (await b.read_holding_registers(0, count=1)).isError()  # a is now the idlest
        request = struct.pack(">HHHB", 1, 0, 6, 1) + bytes([3, 0, 0, 0, 1])
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        writer.write(request)
        assert len(await asyncio.wait_for(reader.readexactly(11), 5)) == 11  # answered, not refused
        writer.close()
        assert not (await b.read_holding_registers(0, count=1)).isError()
        assert server.connection_count <= 2
    finally:
        a.close()
        b.close()
        await server.aclose()


async def test_idle_client_is_dropped() -> None:
    events: list[FieldbusEvent] = []
    server = await _server(events, idle_timeout_s=0.2)
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        t0 = time.monotonic()
        assert await asyncio.wait_for(reader.read(), 5) == b""
        assert 0.15 < time.monotonic() - t0 < 3
        writer.close()
        assert server.connection_count == 0
    finally:
        await server.aclose()


async def test_heartbeat_counts_with_injected_sleep() -> None:
    ticks: asyncio.Queue[None] = asyncio.Queue()
    slept: list[float] = []

    async def sleep(seconds: float) -> None:
        slept.append(seconds)
        await ticks.get()

    server = ModbusServer(ModbusSection(port=0), sleep=sleep)
    await server.start(lambda e: None)
    try:
        for _ in range(3):
            ticks.put_nowait(None)
        for _ in range(10):
            await asyncio.sleep(0)
        assert server.image.get("heartbeat") == 3
        assert slept[:3] == [1.0, 1.0, 1.0]
    finally:
        await server.aclose()


async def test_read_latency_p50_p99(served: tuple[ModbusServer, list[FieldbusEvent]]) -> None:
    server, _ = served
    plc = await _client(server.port)
    samples: list[float] = []
    try:
        for _ in range(300):
            t0 = time.perf_counter()
            rr = await plc.read_holding_registers(0, count=21)
            samples.append((time.perf_counter() - t0) * 1000)
            assert not rr.isError()
    finally:
        plc.close()
    samples.sort()
    p50, p99 = samples[len(samples) // 2], samples[int(len(samples) * 0.99)]
    print(f"\nmodbus FC3 x21 read over loopback: p50 {p50:.2f} ms, p99 {p99:.2f} ms")
    assert p99 < 50.0


async def test_bind_failure_is_a_fieldbus_error(served: tuple[ModbusServer, list[FieldbusEvent]]) -> None:
    from edge.fieldbus.base import FieldbusError

    server, _ = served
    other = ModbusServer(ModbusSection(port=server.port), sleep=Never())
    with pytest.raises(FieldbusError, match=rf"cannot listen on 127.0.0.1:{server.port}"):
        await other.start(lambda e: None)


def test_allow_list_matching() -> None:
    server = ModbusServer(ModbusSection(allow_clients=["10.1.0.0/16", "::1/128"]), sleep=Never())
    assert server.allows("10.1.2.3")
    assert server.allows("::ffff:10.1.2.3"), "IPv4-mapped IPv6 peers match their IPv4 network"
    assert server.allows("::1")
    assert not server.allows("10.2.0.1")
    assert not server.allows("?"), "an unknown peer is refused"


async def test_random_garbage_never_hurts_other_clients() -> None:
    import random

    events: list[FieldbusEvent] = []
    server = await _server(events, idle_timeout_s=0.3)
    await server.show_result(result(21))
    plc = await _client(server.port)
    rng = random.Random(4)
    try:
        for _ in range(25):
            payload = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
            await _raw_exchange(server.port, payload)  # answered, dropped or idled out: all fine
            assert (await plc.read_holding_registers(5, count=1)).registers == [21]
        assert server.connection_count == 1, "only the well-behaved client is left"
    finally:
        plc.close()
        await server.aclose()


async def test_close_ends_sessions_of_a_plc_that_keeps_scanning() -> None:
    """A PLC polling flat out must not keep the server open: aclose() returns promptly every time
    (on Python 3.11 a cancel that lands as a read completes can be lost inside asyncio.wait_for)."""
    for _ in range(15):
        events: list[FieldbusEvent] = []
        server = await _server(events)
        plc = await _client(server.port)

        async def scan(plc: AsyncModbusTcpClient = plc, events: list[FieldbusEvent] = events) -> None:
            with contextlib.suppress(Exception):
                while True:
                    await plc.write_registers(102, [len(events) & 0xFFFF, 0])

        task = asyncio.ensure_future(scan())
        while len(events) < 20:
            await asyncio.sleep(0.001)
        t0 = time.perf_counter()
        await asyncio.wait_for(server.aclose(), 3.0)
        assert time.perf_counter() - t0 < 1.0
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        plc.close()
