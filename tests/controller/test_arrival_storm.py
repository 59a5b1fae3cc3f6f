"""One bag at a time (issue 18 item 3): a storm of triggers over Modbus gives one cycle, the rest
refused and counted, and the counts are in the registers the PLC reads."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient

from edge.config import StationConfig
from edge.controller.journal import JournalDb
from edge.controller.sim_station import SimulatedStation
from edge.fieldbus.base import ArrivalRefusal, BagArrived
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.registers import BY_NAME, TRIGGER_COMMAND
from edge.packml import Command, State
from tests.controller.sim_helpers import scanned_sim_station

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]


@pytest.fixture
async def sim(tmp_path: Path) -> AsyncIterator[SimulatedStation]:
    cfg = StationConfig.model_validate({"modbus": {"port": 0}, "opcua": {"enabled": False}})
    # the real station on the simulated plant, without the built-in PLC; its Modbus server listening
    async with scanned_sim_station(tmp_path, cfg, start_hub=True) as s:
        yield s


async def _until(sim: SimulatedStation, done: object, what: str) -> None:
    for _ in range(4000):
        if callable(done) and done():
            return
        await sim.clock.sleep(0.05)
    raise AssertionError(f"never: {what}")


def _modbus_port(sim: SimulatedStation) -> int:
    (server,) = [e for e in sim.station.fieldbus.endpoints if isinstance(e, ModbusServer)]  # type: ignore[attr-defined]
    return server.port


async def _execute(sim: SimulatedStation) -> None:
    st = sim.station
    assert await st.command(Command.RESET)
    await _until(sim, lambda: st.machine.state is State.EXECUTE or st.machine.state is State.IDLE, "Idle")
    assert await st.command(Command.START)
    await _until(sim, lambda: st.machine.state is State.EXECUTE, "Execute")
    await _until(sim, lambda: st.station_status().ready, "ready")


async def test_twenty_triggers_in_8_ms_give_one_cycle_and_nineteen_refusals(
    sim: SimulatedStation, tmp_path: Path
) -> None:
    await _execute(sim)
    await sim.conveyor.next_bag()
    plc = AsyncModbusTcpClient("127.0.0.1", port=_modbus_port(sim), timeout=2, retries=0, reconnect_delay=0)
    assert await plc.connect()
    try:
        # 20 FC16 writes of the trigger, as fast as the link carries them, then wait for the bag.
        t0 = time.perf_counter()
        for _ in range(20):
            rr = await plc.write_registers(BY_NAME["command"].address, [TRIGGER_COMMAND])
            assert not rr.isError()
        elapsed_ms = (time.perf_counter() - t0) * 1000
        st = sim.station
        await _until(sim, lambda: st.cycle.gate.refused == 19, "19 refusals")
        await _until(sim, lambda: st.cycle.last_result is not None, "the bag's final record")
        await _until(sim, lambda: st.publisher.shown is not None, "the result shown")
        seq = (await plc.read_holding_registers(BY_NAME["sequence"].address, count=1)).registers[0]
        assert not (await plc.write_register(BY_NAME["ack_sequence"].address, seq)).isError()
        await _until(sim, lambda: st.publisher.pending == 0 and st.cycle.idle, "the ack")
        await asyncio.sleep(0.3)  # the status loop shows the counts
        rr = await plc.read_holding_registers(BY_NAME["arrival_count"].address, count=4)
        assert not rr.isError()
        assert rr.registers == [1, 19, int(ArrivalRefusal.BAG_HELD), 0]
        assert st.cycle.counters["arrived"] == 1 and st.cycle.counters["arrivals_refused"] == 19
        assert st.status()["counters"]["arrivals_refused"] == 19  # `edge status`
    finally:
        plc.close()
    db = JournalDb(tmp_path / sim.cfg.journal.file)
    try:
        assert len(db.history()) == 1  # one bag, one record
    finally:
        db.close()
    assert elapsed_ms < 400  # the storm really was a storm (8 ms on the rig)


async def test_an_arrival_just_after_one_is_a_debounce_refusal_and_photo_eye_chatter(
    sim: SimulatedStation,
) -> None:
    await _execute(sim)
    st = sim.station
    st.cycle.gate.holding = False  # as if the first bag's cycle had ended at once
    gate = st.cycle.gate
    assert gate.offer("modbus", 100.0).accepted
    gate.release()
    assert gate.offer("gpio", 100.2).refusal is ArrivalRefusal.DEBOUNCE
    assert gate.offer("gpio", 100.6).accepted
    assert (gate.refused, gate.chatter) == (1, 1)
    st.handle_event(BagArrived("gpio"))  # the eye re-made while the bag is held
    assert (gate.refused, gate.chatter, gate.last_refusal) == (2, 2, ArrivalRefusal.BAG_HELD)
