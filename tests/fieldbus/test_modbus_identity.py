"""FC43/14 device identification and the one unit ID, over loopback with pymodbus as the PLC."""

from __future__ import annotations

import asyncio
import struct
from collections.abc import AsyncIterator

import pytest
from pymodbus.client import AsyncModbusTcpClient

import edge
from edge.clock import FixedClockSync
from edge.fieldbus.base import FieldbusEvent
from edge.fieldbus.config import ModbusSection
from edge.fieldbus.device_id import read_device_identification
from edge.fieldbus.modbus_pdu import RegisterImage, handle_pdu, refuse_unit
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.registers import BY_NAME, REGISTER_MAP_VERSION, package_version

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]


class Never:
    async def __call__(self, seconds: float) -> None:
        await asyncio.Event().wait()


async def _server(**overrides: object) -> tuple[ModbusServer, list[FieldbusEvent]]:
    events: list[FieldbusEvent] = []
    cfg = ModbusSection(port=0, **overrides)  # type: ignore[arg-type]
    server = ModbusServer(cfg, sleep=Never(), clock_sync=FixedClockSync(True))
    await server.start(events.append)
    return server, events


async def _client(port: int) -> AsyncModbusTcpClient:
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0, reconnect_delay=0)
    assert await client.connect()
    return client


@pytest.fixture
async def served() -> AsyncIterator[ModbusServer]:
    server, _ = await _server()
    yield server
    await server.aclose()


async def test_device_identification_basic_and_regular_over_loopback(served: ModbusServer) -> None:
    plc = await _client(served.port)
    try:
        basic = await plc.read_device_information(read_code=1, object_id=0)
        assert not basic.isError()
        assert basic.conformity == 0x82
        assert basic.information == {0: b"edge-bagdim", 1: b"edge-bagdim", 2: edge.__version__.encode()}
        regular = await plc.read_device_information(read_code=2, object_id=0)
        assert regular.information == {
            0: b"edge-bagdim", 1: b"edge-bagdim", 2: edge.__version__.encode(),
            4: b"Grain-bag dimensioning station", 5: b"edge-bagdim station",
        }  # fmt: skip
        one = await plc.read_device_information(read_code=4, object_id=2)
        assert one.information == {2: edge.__version__.encode()}
        # An object not offered, asked for alone: exception 02.
        missing = await plc.read_device_information(read_code=4, object_id=3)
        assert missing.isError() and missing.exception_code == 0x02
    finally:
        plc.close()


def test_device_identification_bad_requests_get_exceptions_not_tracebacks() -> None:
    img = RegisterImage()
    cases = {
        bytes([0x2B, 0x0D, 1, 0]): (0x01, "MEI type 13 is not supported (only 14)"),
        bytes([0x2B]): (0x01, "MEI type None is not supported (only 14)"),
        bytes([0x2B, 0x0E, 1]): (0x03, "FC43/14 request is 3 bytes, not 4"),
        bytes([0x2B, 0x0E, 9, 0]): (0x03, "read device id code 9 is not 1..4"),
        bytes([0x2B, 0x0E, 4, 0x80]): (0x02, "device object 128 not offered"),
    }
    for pdu, (code, why) in cases.items():
        assert handle_pdu(pdu, img) == (bytes([0xAB, code]), [], why)
    # Stream access from an object id past the stream's end restarts at 0.
    resp = read_device_identification(bytes([0x2B, 0x0E, 1, 0x40]))
    assert resp[:7] == bytes([0x2B, 0x0E, 1, 0x82, 0, 0, 3]) and resp[7] == 0


async def test_version_registers_hold_the_package_version(served: ModbusServer) -> None:
    plc = await _client(served.port)
    try:
        start = BY_NAME["version_major"].address
        regs = (await plc.read_holding_registers(start, count=4)).registers
        assert tuple(regs[:3]) == package_version() == tuple(int(p) for p in edge.__version__.split("."))
        assert regs[3] == REGISTER_MAP_VERSION == 3
    finally:
        plc.close()


async def test_only_the_configured_unit_id_is_answered_others_get_0b() -> None:
    server, _ = await _server(unit_id=7)
    plc = await _client(server.port)
    try:
        assert not (await plc.read_holding_registers(0, count=1, device_id=7)).isError()
        assert not (await plc.read_holding_registers(0, count=1, device_id=255)).isError()
        for other in (0, 1, 8, 254):
            rr = await plc.read_holding_registers(0, count=1, device_id=other)
            assert rr.isError() and rr.exception_code == 0x0B, other
        # A write to another unit changes nothing here.
        rr = await plc.write_register(BY_NAME["ack_sequence"].address, 5, device_id=1)
        assert rr.isError() and rr.exception_code == 0x0B
        assert (await plc.read_holding_registers(101, count=1, device_id=7)).registers == [0]
        ident = await plc.read_device_information(read_code=1, device_id=1)
        assert ident.isError() and ident.exception_code == 0x0B
    finally:
        plc.close()
        await server.aclose()


async def test_unit_255_is_refused_when_configured_so() -> None:
    server, _ = await _server(answer_unit_255=False)
    plc = await _client(server.port)
    try:
        assert not (await plc.read_holding_registers(0, count=1, device_id=1)).isError()
        rr = await plc.read_holding_registers(0, count=1, device_id=255)
        assert rr.isError() and rr.exception_code == 0x0B
    finally:
        plc.close()
        await server.aclose()


async def test_raw_frame_to_another_unit_echoes_its_header_with_exception_0b(served: ModbusServer) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", served.port)
    try:
        writer.write(struct.pack(">HHHB", 0xBEEF, 0, 6, 17) + bytes([3, 0, 1, 0, 1]))
        resp = await asyncio.wait_for(reader.readexactly(9), 5)
        assert resp == struct.pack(">HHHB", 0xBEEF, 0, 3, 17) + bytes([0x83, 0x0B])
    finally:
        writer.close()


def test_refuse_unit_is_pure_and_names_the_unit() -> None:
    assert refuse_unit(bytes([0x10, 0, 100, 0, 1, 2, 0, 9]), 3) == (
        bytes([0x90, 0x0B]), [], "unit ID 3 is not served here",
    )  # fmt: skip
    assert ModbusSection().answers_unit(1) and ModbusSection().answers_unit(255)
    assert not ModbusSection().answers_unit(0)
