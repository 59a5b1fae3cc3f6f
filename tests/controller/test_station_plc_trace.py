"""The station end to end on the simulated plant: a PLC's refused command leaves its verdict in the
status the buses show, and a bag's tracking ID goes from the arrival to the journal and the result."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from edge.controller.journal import JournalDb
from edge.controller.publisher import to_result
from edge.controller.sim_station import SimulatedStation
from edge.fieldbus.base import BagArrived, CommandOutcome, CommandReceived
from edge.packml import Command, CommandRefusal, State
from tests.controller.sim_helpers import scanned_sim_station

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]


@pytest.fixture
async def sim(tmp_path: Path) -> AsyncIterator[SimulatedStation]:
    async with scanned_sim_station(tmp_path) as s:
        yield s


async def _until(sim: SimulatedStation, done: object, what: str) -> None:
    for _ in range(4000):
        if callable(done) and done():
            return
        await sim.clock.sleep(0.05)
    raise AssertionError(f"never: {what}")


async def test_a_refused_plc_command_is_in_the_bus_status_with_its_reason(sim: SimulatedStation) -> None:
    st = sim.station
    assert st.station_status().last_command is None
    st.handle_event(CommandReceived(Command.START, "modbus"))  # Stopped: Start is not legal
    await _until(sim, lambda: st.station_status().last_command is not None, "a verdict")
    assert st.station_status().last_command == CommandOutcome(
        1, int(Command.START), CommandRefusal.NOT_IN_STATE, "modbus"
    )
    assert await st.command(Command.RESET, "cli")
    assert st.station_status().last_command == CommandOutcome(
        2, int(Command.RESET), CommandRefusal.NONE, "cli"
    )


async def test_the_plcs_tracking_id_is_journalled_and_published_with_the_bag(
    sim: SimulatedStation, tmp_path: Path
) -> None:
    st = sim.station
    assert await st.command(Command.RESET)
    await _until(sim, lambda: st.machine.state is State.IDLE, "Idle")
    assert await st.command(Command.START)
    await _until(sim, lambda: st.machine.state is State.EXECUTE, "Execute")
    await sim.conveyor.next_bag()
    st.handle_event(BagArrived("modbus", 4_000_000_001))
    await _until(sim, lambda: st.cycle.last_result is not None, "a final record")
    rec = st.cycle.last_result
    assert rec is not None and rec.tracking_id == 4_000_000_001 and rec.source == "modbus"
    assert isinstance(rec.clock_synced, bool)
    published = to_result(rec)
    assert (published.tracking_id, published.clock_synced) == (4_000_000_001, rec.clock_synced)
    db = JournalDb(tmp_path / sim.cfg.journal.file)
    try:
        (row,) = db.history()
        assert row.tracking_id == 4_000_000_001
    finally:
        db.close()
