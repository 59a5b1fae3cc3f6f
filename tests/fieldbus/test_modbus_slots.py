"""Connection slots and the write allow-list: the pure rules, then the server over loopback with
pymodbus clients (the PLC, a SCADA tap) and raw sockets that never send a frame."""

from __future__ import annotations

import asyncio
import contextlib
import struct
from collections.abc import AsyncIterator

import pytest
from pymodbus.client import AsyncModbusTcpClient
from structlog.testing import capture_logs

from edge.config import ConfigError, config_from_dict
from edge.fieldbus.base import FieldbusEvent
from edge.fieldbus.config import ModbusSection
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.modbus_slots import Admit, Refuse, Slot, make_room
from edge.fieldbus.registers import BY_NAME, TRIGGER_COMMAND
from tests.fieldbus.test_modbus_server import Never

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]

PLC = "127.0.0.2"  # the write client in these tests; 127.0.0.1 is a read-only tap


# --- the pure rules ---------------------------------------------------------------------------------


def test_a_free_slot_admits_without_eviction() -> None:
    assert make_room([Slot("a", True, 0.0)], can_write=True, max_connections=4, now_s=1.0) == Admit()


def test_a_full_server_evicts_the_silent_connection_before_the_idlest() -> None:
    silent = Slot("never", False, 5.0)
    slots = [Slot("old", False, 0.0, last_frame_s=1.0), silent, Slot("plc", True, 0.0, last_frame_s=9.0)]
    got = make_room(slots, can_write=True, max_connections=3, now_s=10.0)
    assert got == Admit(silent, "never sent a frame in 5.0 s")


def test_without_silent_connections_the_longest_idle_goes() -> None:
    idlest = Slot("old", True, 0.0, last_frame_s=1.0)
    slots = [idlest, Slot("b", True, 0.0, last_frame_s=9.0)]
    got = make_room(slots, can_write=True, max_connections=2, now_s=10.0)
    assert got == Admit(idlest, "longest idle (9.0 s)")


def test_read_only_clients_never_hold_the_plcs_slot() -> None:
    taps = [Slot(f"tap{i}", False, 0.0, last_frame_s=float(i)) for i in range(3)]
    got = make_room(taps, can_write=False, max_connections=4, now_s=10.0)
    assert isinstance(got, Admit) and got.evict is taps[0]  # a tap makes room among taps
    assert make_room(taps, can_write=True, max_connections=4, now_s=10.0) == Admit()  # the PLC's slot


def test_a_read_only_newcomer_never_evicts_a_plc_that_spoke() -> None:
    plcs = [Slot("plc", True, 0.0, last_frame_s=1.0), Slot("plc2", True, 0.0, last_frame_s=2.0)]
    got = make_room(plcs, can_write=False, max_connections=2, now_s=10.0)
    assert got == Refuse("max_connections 2, every slot held by a write client that spoke")


# --- config -----------------------------------------------------------------------------------------


def test_write_clients_default_to_the_single_hosts_in_allow_clients() -> None:
    cfg = ModbusSection(allow_clients=["192.168.10.10/32", "192.168.20.0/24"])
    assert cfg.writers() == ["192.168.10.10/32"]
    assert ModbusSection().writers() == ["127.0.0.1/32", "::1/128"]


@pytest.mark.parametrize(
    ("modbus", "message"),
    [
        (
            {"allow_clients": ["10.0.0.0/8"]},
            "allow_clients names only networks, so the PLC's address is not known: set write_clients",
        ),
        ({"write_clients": ["plc"]}, "write_clients entry 'plc' is not an address or CIDR network"),
        (
            {"write_clients": ["10.0.0.5/32"]},
            "write_clients entry '10.0.0.5/32' is not within allow_clients (127.0.0.1/32, ::1/128)",
        ),
    ],
)
def test_bad_write_clients_are_clear_errors(modbus: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        config_from_dict({"modbus": modbus})


# --- over loopback ----------------------------------------------------------------------------------


@pytest.fixture
async def plc_server() -> AsyncIterator[tuple[ModbusServer, list[FieldbusEvent]]]:
    events: list[FieldbusEvent] = []
    cfg = ModbusSection(port=0, max_connections=3, allow_clients=["127.0.0.0/8"], write_clients=[f"{PLC}/32"])
    server = ModbusServer(cfg, sleep=Never())
    await server.start(events.append)
    yield server, events
    await server.aclose()


async def _client(port: int, source: str) -> AsyncModbusTcpClient:
    client = AsyncModbusTcpClient(
        "127.0.0.1", port=port, timeout=2, retries=0, reconnect_delay=0, source_address=(source, 0)
    )
    assert await client.connect()
    return client


async def test_idle_sockets_filling_every_slot_do_not_lock_the_plc_out(
    plc_server: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, _ = plc_server
    # Raw sockets that connect and never send a frame, more than there are slots.
    idle = [await asyncio.open_connection("127.0.0.1", server.port) for _ in range(4)]
    await asyncio.sleep(0.1)
    with capture_logs() as logs:
        plc = await _client(server.port, PLC)
        try:
            rr = await plc.read_holding_registers(0, count=4)
            assert not rr.isError()
            assert not (await plc.write_register(BY_NAME["plc_heartbeat"].address, 7)).isError()
        finally:
            plc.close()
    # The silent taps made room among themselves; the PLC's slot was still free.
    assert not [e for e in logs if e["event"] == "modbus_client_refused"]
    assert server.connection_count <= 3
    for _, writer in idle:
        writer.close()


async def test_a_plc_evicts_a_silent_socket_from_the_only_slot() -> None:
    events: list[FieldbusEvent] = []
    cfg = ModbusSection(port=0, max_connections=1, allow_clients=["127.0.0.0/8"], write_clients=[f"{PLC}/32"])
    server = ModbusServer(cfg, sleep=Never())
    await server.start(events.append)
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        await asyncio.sleep(0.1)
        with capture_logs() as logs:
            plc = await _client(server.port, PLC)
            try:
                assert not (await plc.read_holding_registers(0, count=4)).isError()
            finally:
                plc.close()
        assert await asyncio.wait_for(reader.read(), 5) == b""  # the silent socket was closed
        writer.close()
        evicted = [e for e in logs if e["event"] == "modbus_client_evicted"]
        assert len(evicted) == 1 and evicted[0]["why"].startswith("never sent a frame in ")
        assert evicted[0]["for_peer"] == PLC and evicted[0]["peer"] == "127.0.0.1"
    finally:
        await server.aclose()


async def test_a_read_only_client_reads_but_its_writes_get_exception_01(
    plc_server: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, events = plc_server
    tap = await _client(server.port, "127.0.0.1")
    try:
        assert not (await tap.read_holding_registers(0, count=40)).isError()
        for name, value in [("command", TRIGGER_COMMAND), ("ack_sequence", 1), ("plc_heartbeat", 3)]:
            rr = await tap.write_register(BY_NAME[name].address, value)
            assert rr.isError() and rr.exception_code == 0x01, name
        rr = await tap.write_registers(BY_NAME["plc_heartbeat"].address, [4, 0])
        assert rr.isError() and rr.exception_code == 0x01
        rr = await tap.write_coil(BY_NAME["bag_arrived"].address, True)
        assert rr.isError() and rr.exception_code == 0x01
        rr = await tap.readwrite_registers(
            read_address=0, read_count=1, write_address=BY_NAME["command"].address, values=[TRIGGER_COMMAND]
        )
        assert rr.isError() and rr.exception_code == 0x01
        assert events == []  # nothing the tap wrote reached the station
        assert server.image.get("command") == 0
    finally:
        tap.close()
    plc = await _client(server.port, PLC)
    try:
        assert not (await plc.write_register(BY_NAME["plc_heartbeat"].address, 9)).isError()
        assert len(events) == 1
    finally:
        plc.close()


async def test_read_only_taps_leave_the_plc_a_slot(
    plc_server: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, _ = plc_server
    taps: list[AsyncModbusTcpClient] = []
    try:
        for _ in range(3):  # every tap speaks at once, so none is "silent"
            taps.append(await _client(server.port, "127.0.0.1"))
            assert not (await taps[-1].read_holding_registers(0, count=1)).isError()
            await asyncio.sleep(0.02)
        assert server.connection_count == 2  # the third tap took the idlest tap's slot
        plc = await _client(server.port, PLC)
        try:
            assert not (await plc.read_holding_registers(0, count=1)).isError()
            assert server.connection_count == 3
        finally:
            plc.close()
    finally:
        for tap in taps:
            with contextlib.suppress(Exception):
                tap.close()


async def test_a_raw_write_from_a_read_only_peer_is_answered_with_exception_01(
    plc_server: tuple[ModbusServer, list[FieldbusEvent]],
) -> None:
    server, events = plc_server
    reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
    try:
        writer.write(struct.pack(">HHHBBHH", 7, 0, 6, 1, 6, BY_NAME["command"].address, TRIGGER_COMMAND))
        resp = await asyncio.wait_for(reader.readexactly(9), 5)
        assert resp == struct.pack(">HHHBBB", 7, 0, 3, 1, 0x86, 0x01)
        assert events == []
    finally:
        writer.close()


def test_an_unset_write_clients_survives_a_config_round_trip() -> None:
    """A config dumped and validated again (as `apply_calibration` does) keeps write_clients unset."""
    cfg = config_from_dict({"modbus": {"allow_clients": ["192.168.10.10/32"]}})
    again = config_from_dict(cfg.model_dump())
    assert again.modbus.write_clients is None and again.modbus.writers() == ["192.168.10.10/32"]
