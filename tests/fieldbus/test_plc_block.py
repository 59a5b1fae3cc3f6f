"""deploy/plc/FB_Dimensioner.st, run as its Python transliteration (tests/fieldbus/plc_block.py)
in a PLC scan loop that talks real Modbus TCP (pymodbus) to the station's server over loopback."""

from __future__ import annotations

import re
from collections.abc import AsyncIterator
from dataclasses import replace
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient

from edge.clock import FixedClockSync
from edge.fieldbus.base import BagArrived, FieldbusEvent
from edge.fieldbus.config import ModbusSection, WordOrder
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.registers import BY_NAME, RESULT_BLOCK_COUNT, words_from_32
from tests.fieldbus.helpers import Ticks, result
from tests.fieldbus.plc_block import FB_Dimensioner

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(60)]

ST = Path(__file__).resolve().parents[2] / "deploy" / "plc" / "FB_Dimensioner.st"
PY = Path(__file__).resolve().parent / "plc_block.py"
SCAN_S = 0.1  # PLC time per scan


class Plc:
    """A PLC program: each scan reads holding 0..39, runs the block, writes the ack it asks for."""

    def __init__(self, client: AsyncModbusTcpClient, ticks: Ticks, word_swap: bool = False) -> None:
        self.client, self.ticks, self.t = client, ticks, 0.0
        self.fb = FB_Dimensioner(now=lambda: self.t, xWordSwap=word_swap)
        self.heartbeat_on = True
        self.drop_acks = False
        self.taken: list[tuple[int, int, float, float, float]] = []

    async def scan(self) -> None:
        self.t = round(self.t + SCAN_S, 6)
        if self.heartbeat_on and round(self.t / SCAN_S) % 10 == 0:
            await self.ticks.tick()  # the station's heartbeat: once a PLC second
        try:
            rr = await self.client.read_holding_registers(0, count=RESULT_BLOCK_COUNT)
            ok = not rr.isError()
        except Exception:  # a lost link: the block sees a failed read
            ok = False
        if ok:
            self.fb.aResult = list(rr.registers)
        self.fb.xReadDone, self.fb.xReadError = ok, not ok
        self.fb()
        fb = self.fb
        if fb.xNewResult:
            self.taken.append((fb.uiSequence, fb.udiTrackingId, fb.rLength_mm, fb.rWidth_mm, fb.rHeight_mm))
        if fb.xWriteAck and not self.drop_acks:
            await self.client.write_register(BY_NAME["ack_sequence"].address, fb.uiAckSequence)

    async def scans(self, n: int) -> None:
        for _ in range(n):
            await self.scan()


async def _station(word_order: WordOrder = "ABCD") -> tuple[ModbusServer, list[FieldbusEvent], Ticks]:
    events: list[FieldbusEvent] = []
    ticks = Ticks()
    cfg = ModbusSection(port=0, word_order=word_order)  # as `edge fieldbus serve --sim`: loopback
    server = ModbusServer(cfg, sleep=ticks, clock_sync=FixedClockSync(True))
    await server.start(events.append)
    return server, events, ticks


@pytest.fixture
async def line() -> AsyncIterator[tuple[ModbusServer, list[FieldbusEvent], Plc]]:
    server, events, ticks = await _station()
    client = AsyncModbusTcpClient("127.0.0.1", port=server.port, timeout=1, retries=0, reconnect_delay=0)
    assert await client.connect()
    yield server, events, Plc(client, ticks)
    client.close()
    await server.aclose()


async def test_the_block_takes_each_result_once_with_its_tracking_id(
    line: tuple[ModbusServer, list[FieldbusEvent], Plc],
) -> None:
    server, events, plc = line
    await plc.client.write_registers(
        BY_NAME["plc_tracking_id"].address, words_from_32(4711, "uint32", "ABCD")
    )
    await plc.client.write_register(BY_NAME["command"].address, 100)
    assert [e for e in events if isinstance(e, BagArrived)] == [BagArrived("modbus", 4711)]
    await server.show_result(replace(result(1, length_mm=612.3), tracking_id=4711, clock_synced=True))
    await server.show_result(replace(result(2, length_mm=500.0), tracking_id=4712, clock_synced=False))
    await plc.scans(5)
    assert plc.taken == [(1, 4711, 612.3, 401.7, 152.4), (2, 4712, 500.0, 401.7, 152.4)]
    assert plc.fb.xClockUnsynced and plc.fb.udiResultTime == int(result(2).timestamp.timestamp())
    assert plc.fb.uiRepeats == 0 and not plc.fb.xHeartbeatFault
    assert server.link.handshake.result_valid is False, "both acknowledged"


async def test_a_repeated_sequence_is_a_repeat_not_a_new_bag(
    line: tuple[ModbusServer, list[FieldbusEvent], Plc],
) -> None:
    server, _, plc = line
    await server.show_result(result(7))
    plc.drop_acks = True  # the ack write is lost: the station keeps showing 7
    await plc.scans(3)
    assert [t[0] for t in plc.taken] == [7] and plc.fb.uiRepeats == 2
    plc.drop_acks = False
    await plc.scans(2)  # a third repeat, acknowledged this time; then nothing valid
    assert plc.fb.uiRepeats == 3 and server.link.handshake.result_valid is False
    # The station shows 7 again (as after a restart with the ack unjournalled): acked, not taken.
    await server.show_result(result(7))
    await plc.scans(2)
    assert [t[0] for t in plc.taken] == [7] and plc.fb.uiRepeats == 4
    assert server.link.handshake.result_valid is False
    await server.show_result(result(8))
    await plc.scans(1)
    assert [t[0] for t in plc.taken] == [7, 8]


async def test_heartbeat_loss_raises_the_fault_output_and_recovery_clears_it(
    line: tuple[ModbusServer, list[FieldbusEvent], Plc],
) -> None:
    _, _, plc = line
    await plc.scans(50)  # 5 s of PLC time with the heartbeat counting
    assert not plc.fb.xHeartbeatFault
    plc.heartbeat_on = False
    await plc.scans(29)  # 2.9 s: still inside the 3 s timeout
    assert not plc.fb.xHeartbeatFault
    await plc.scans(2)
    assert plc.fb.xHeartbeatFault
    plc.heartbeat_on = True
    await plc.scans(10)
    assert not plc.fb.xHeartbeatFault


async def test_a_lost_link_ends_in_the_heartbeat_fault() -> None:
    server, _, ticks = await _station()
    client = AsyncModbusTcpClient("127.0.0.1", port=server.port, timeout=0.2, retries=0, reconnect_delay=0)
    assert await client.connect()
    plc = Plc(client, ticks)
    try:
        await plc.scans(20)
        assert not plc.fb.xHeartbeatFault
        await server.aclose()
        plc.heartbeat_on = False
        await plc.scans(31)
        assert plc.fb.xReadError and plc.fb.xHeartbeatFault
    finally:
        client.close()
        await server.aclose()


async def test_cdab_stations_need_the_word_swap_input() -> None:
    server, _, ticks = await _station("CDAB")
    client = AsyncModbusTcpClient("127.0.0.1", port=server.port, timeout=1, retries=0, reconnect_delay=0)
    assert await client.connect()
    try:
        plc = Plc(client, ticks, word_swap=True)
        await server.show_result(replace(result(1), tracking_id=0x00012345))
        await plc.scans(1)
        assert plc.taken[0][:2] == (1, 0x00012345)
    finally:
        client.close()
        await server.aclose()


def _st_assignments() -> list[str]:
    body = ST.read_text(encoding="utf-8").split("END_VAR\n\n")[-1]
    body = re.sub(r"\(\*.*?\*\)", "", body, flags=re.S)
    return re.findall(r"^\s*(\w+)(?:\(| :=)", body, flags=re.M)


def _py_assignments() -> list[str]:
    body = PY.read_text(encoding="utf-8").split("def __call__(self) -> None:")[-1]
    names = re.findall(r"^\s*(?:self\.)?(\w+)(?:\(| = )", body, flags=re.M)
    return [n for n in names if n != "aResult"]  # the Python's local alias of the input


def test_the_transliteration_follows_the_structured_text_statement_by_statement() -> None:
    st, py = _st_assignments(), _py_assignments()
    assert st[:3] == ["xNewResult", "xWriteAck", "uiState"] and st[-2:] == ["tonHeartbeat", "xHeartbeatFault"]
    assert py == st
