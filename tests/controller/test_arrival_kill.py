"""A real `edge run --sim` killed with SIGKILL right after the PLC saw its trigger taken
(issue 18 item 3): every arrival `arrival_count` acknowledged is in the journal, and a trigger storm
on top of the running line is refused and counted, not cycled."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient

from edge.controller.journal import JournalDb
from edge.fieldbus.registers import BY_NAME, TRIGGER_COMMAND, StatusBit

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _connect(port: int, proc: subprocess.Popen[bytes]) -> AsyncModbusTcpClient:
    for _ in range(1200):
        assert proc.poll() is None, "edge run --sim ended early"
        client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0, reconnect_delay=0)
        if await client.connect():
            return client
        await asyncio.sleep(0.1)
    raise AssertionError("the simulated station never served Modbus")


async def _words(plc: AsyncModbusTcpClient, name: str, count: int) -> list[int]:
    rr = await plc.read_holding_registers(BY_NAME[name].address, count=count)
    assert not rr.isError(), rr
    return list(rr.registers)


async def test_kill_9_after_an_acknowledged_arrival_loses_nothing(
    tmp_path: Path, seed_shelf: Callable[[Path], None]
) -> None:
    port, state = _free_port(), tmp_path / "state"
    seed_shelf(state)
    env = {**{k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "edge", "run", "--sim", "--time-scale", "0", "--state-dir", str(state),
         "--modbus-port", str(port), "--opcua-port", "0"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path, env=env,
    )  # fmt: skip
    try:
        plc = await _connect(port, proc)
        try:
            for _ in range(1200):  # the simulated operator brings the station to Execute
                (bits,) = await _words(plc, "status_bits", 1)
                if bits >> StatusBit.READY & 1:
                    break
                await asyncio.sleep(0.05)
            for _ in range(20):  # a trigger storm, on top of the line's own PLC
                rr = await plc.write_register(BY_NAME["command"].address, TRIGGER_COMMAND)
                assert not rr.isError()
            for _ in range(1200):
                taken, refused, why, _ = await _words(plc, "arrival_count", 4)
                if taken >= 1 and refused >= 19:
                    break
                await asyncio.sleep(0.01)
        finally:
            plc.close()
        proc.send_signal(signal.SIGKILL)  # at once: the PLC has just seen its trigger taken
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert taken >= 1 and refused >= 19 and why in (1, 2)
    db = JournalDb(state / "journal.sqlite3")
    try:
        rows = db.history()
    finally:
        db.close()
    # Every arrival the PLC saw counted is in the journal (a trigger taken is journalled first).
    assert len(rows) >= taken
    assert len(rows) <= taken + 1  # and the storm made no extra bags
