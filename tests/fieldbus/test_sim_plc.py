from __future__ import annotations

import asyncio
from dataclasses import replace

import pytest

from edge.fieldbus.base import (
    BagArrived,
    CommandReceived,
    FieldbusEvent,
    FieldbusValueError,
    PeerHeartbeat,
    ResultAcknowledged,
)
from edge.fieldbus.config import ModbusSection
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.sim import SimulatedPlc
from edge.packml import Command
from tests.fieldbus.helpers import result
from tests.fieldbus.test_modbus_server import Never

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]


async def test_simulated_plc_drains_the_handshake_queue_in_order() -> None:
    events: list[FieldbusEvent] = []
    server = ModbusServer(ModbusSection(port=0, word_order="CDAB", max_queued_results=3), sleep=Never())
    await server.start(events.append)
    ticks: asyncio.Queue[None] = asyncio.Queue()

    async def step(seconds: float) -> None:  # the test decides when the PLC scans
        await ticks.get()

    plc = SimulatedPlc("127.0.0.1", server.port, word_order="CDAB", sleep=step)
    await plc.start()
    try:
        for batch in (range(1, 5), range(5, 9)):  # each batch fills shown + 3 queued: only acks make room
            for seq in batch:
                await server.show_result(result(seq, length_mm=600.0 + seq))
            for _ in range(6):
                ticks.put_nowait(None)
            for _ in range(400):  # until the batch's last ack has landed, not only its read
                if ResultAcknowledged(batch[-1], "modbus") in events:
                    break
                await asyncio.sleep(0.005)
        await plc.send_command(Command.RESET)
        await plc.trigger()
    finally:
        await plc.aclose()
        await server.aclose()
    assert [r["sequence"] for r in plc.received] == list(range(1, 9))
    assert plc.received[0]["length_01mm"] == pytest.approx(601.0)
    assert plc.received[3]["length_mm"] == pytest.approx(604.0, abs=1e-3)
    assert [e for e in events if isinstance(e, ResultAcknowledged)] == [
        ResultAcknowledged(n, "modbus") for n in range(1, 9)
    ]
    assert CommandReceived(Command.RESET, "modbus") in events
    assert BagArrived("modbus") in events
    assert any(isinstance(e, PeerHeartbeat) for e in events)


async def test_simulated_plc_sends_a_tracking_id_with_its_trigger_and_reads_it_back() -> None:
    events: list[FieldbusEvent] = []
    server = ModbusServer(ModbusSection(port=0, word_order="CDAB"), sleep=Never())
    await server.start(events.append)
    ticks: asyncio.Queue[None] = asyncio.Queue()

    async def step(seconds: float) -> None:
        await ticks.get()

    plc = SimulatedPlc("127.0.0.1", server.port, word_order="CDAB", sleep=step)
    await plc.start()
    try:
        await plc.trigger(tracking_id=70_000)
        await plc.trigger()
        with pytest.raises(FieldbusValueError, match=r"simulated PLC: tracking_id -3 is outside"):
            await plc.trigger(tracking_id=-3)
        await server.show_result(replace(result(1), tracking_id=70_000))
        ticks.put_nowait(None)
        for _ in range(400):
            if plc.received:
                break
            await asyncio.sleep(0.005)
    finally:
        await plc.aclose()
        await server.aclose()
    assert [e for e in events if isinstance(e, BagArrived)] == [
        BagArrived("modbus", 70_000),
        BagArrived("modbus"),
    ]
    assert plc.received[0]["tracking_id"] == 70_000


async def test_a_command_cancelled_on_the_wire_still_waits_for_its_reply(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The line's task is cancelled at the end of a run, maybe mid-write: the reply must not arrive
    unasked (pymodbus logs that as an error, which a normal run's console showed as a warning)."""
    events: list[FieldbusEvent] = []
    server = ModbusServer(ModbusSection(port=0), sleep=Never())
    await server.start(events.append)

    async def idle(seconds: float) -> None:
        await asyncio.Event().wait()

    plc = SimulatedPlc("127.0.0.1", server.port, sleep=idle)
    await plc.start()
    try:
        for _ in range(20):
            task = asyncio.ensure_future(plc.send_command(Command.RESET))
            await asyncio.sleep(0)  # the request is on the wire, its reply not yet read
            await asyncio.sleep(0)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
        await asyncio.sleep(0.2)  # any late reply has arrived by now
        await plc.send_command(Command.RESET)  # and the link still works
    finally:
        await plc.aclose()
        await server.aclose()
    unasked = [r for r in caplog.records if "without a corresponding request" in r.getMessage()]
    assert not unasked, unasked[0].getMessage()
    # Some were cancelled before they were sent; those sent were answered, and the last one went through.
    assert 1 < sum(e == CommandReceived(Command.RESET, "modbus") for e in events) <= 21


async def test_a_whole_request_gets_its_reply_before_the_cancellation_is_raised() -> None:
    # A Modbus request cancelled on the wire leaves its reply to arrive unasked (pymodbus logs it as
    # an error); whole_request lets it finish first.
    from edge.fieldbus.sim import whole_request

    replied = asyncio.Event()

    async def request() -> str:
        await asyncio.sleep(0.2)
        replied.set()
        return "reply"

    task = asyncio.create_task(whole_request(request()))
    await asyncio.sleep(0.05)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert replied.is_set()


def test_every_request_of_the_simulated_plcs_is_a_whole_one() -> None:
    # The line's state read once went out bare: cancelled at the end of a run, its reply came unasked
    # and a normal run logged pymodbus's error (tests/controller/test_console.py).
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "edge"
    for path in (root / "fieldbus" / "sim.py", root / "controller" / "sim_plant.py",
                 root / "controller" / "external_line.py"):  # fmt: skip
        lines = path.read_text().splitlines()
        for n, line in enumerate(lines, 1):
            if re.search(r"\._client\.(read|write)_\w+\(", line):
                here = lines[n - 2] + line  # the call may be wrapped onto the line after whole_request(
                assert "whole_request(" in here, f"{path.name}:{n}: {line.strip()}"
