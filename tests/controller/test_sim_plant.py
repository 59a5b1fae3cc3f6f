"""The simulated line when a technician takes the station out of Production: the conveyor belongs
to the PLC and runs on, and the panel operator leaves the PackML commands to the technician."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Callable
from pathlib import Path

import pytest

from edge.config import StationConfig
from edge.controller.errors import StationError
from edge.controller.sim_station import SimulatedStation
from edge.packml import State, UnitMode

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(180)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _until(sim: SimulatedStation, what: str, check: Callable[[], bool]) -> None:
    # Real time: the assembly takes real seconds, and the virtual clock runs only as the plant does.
    for _ in range(3000):
        if check():
            return
        await asyncio.sleep(0.02)
    raise AssertionError(f"never saw {what}")


async def _until_virtual(sim: SimulatedStation, what: str, check: Callable[[], bool]) -> None:
    # Virtual time, in steps of 50 ms: the line's phases (a 2 s run, a 30 s rest) are seen as they
    # begin.  Polled in real time, the virtual clock can leap most of a rest between two looks, and a
    # move started "in the rest" would meet the belt running again.
    for _ in range(20_000):  # 1000 virtual seconds
        if check():
            return
        await sim.clock.sleep(0.05)
    raise AssertionError(f"never saw {what}")


async def test_in_maintenance_the_conveyor_runs_on_and_a_jog_meets_it(tmp_path: Path) -> None:
    cfg = StationConfig.model_validate(
        {"sim": {"render": "thread", "operator_delay_s": 1.0, "transport_s": 2.0, "maintenance_gap_s": 30.0}}
    )
    sim = SimulatedStation(
        cfg, bags=None, time_scale=0.0, modbus_port=_free_port(), opcua_port=_free_port(),
        state_dir=tmp_path, measure_worker="thread",
    )  # fmt: skip
    run = asyncio.ensure_future(sim.run())
    try:
        await _until(sim, "the station", lambda: hasattr(sim, "station") and hasattr(sim, "plc"))
        st = sim.station
        await _until(sim, "Execute", lambda: st.machine.state is State.EXECUTE)  # the operator's Reset, Start
        assert (await st.maintenance.command("abort"))["state"] == "Aborted"
        st.maintenance.set_unit_mode("maintenance")
        await _until(sim, "the PLC reading Maintenance", lambda: sim.plc.unit_mode is UnitMode.MAINTENANCE)

        # The belt keeps moving bags past, unmeasured, and nobody at the panel clears the station.
        # (The first belt run may be the bag already under way at the Abort, which the PLC reports.)
        arrived = -1
        for _ in range(3):
            await _until_virtual(sim, "the belt running", lambda: sim.plant.conveyor_running)
            await _until_virtual(sim, "the belt at rest", lambda: not sim.plant.conveyor_running)
            if arrived < 0:
                await sim.clock.sleep(1.0)
                arrived = st.cycle.counters["arrived"]
        assert st.machine.state is State.ABORTED and st.cycle.counters["arrived"] == arrived

        # Reset homes the rail: in the belt's rest (30 s), as a technician on site would wait for it.
        def station_sees_the_belt_at_rest() -> bool:  # the PLC's next scan tells it, a moment later
            signal = st.signals.get("plc.conveyor_running")
            return not sim.plant.conveyor_running and signal is not None and not signal.value

        await _until_virtual(sim, "the belt running", lambda: sim.plant.conveyor_running)
        await _until_virtual(sim, "the station seeing the belt at rest", station_sees_the_belt_at_rest)
        assert (await st.maintenance.command("clear"))["state"] == "Stopped"
        assert (await st.maintenance.command("reset"))["state"] == "Idle"
        await _until_virtual(sim, "the belt running", lambda: sim.plant.conveyor_running)
        await sim.clock.sleep(0.3)  # the PLC's next scan writes conveyor_running
        with pytest.raises(StationError, match=r"^jog refused: conveyor_stopped does not hold") as ei:
            await st.maintenance.jog(-30.0)
        assert (
            ei.value.hint
            == "make conveyor_stopped hold (`edge status`: permissives), then run `edge jog` again"
        )
    finally:
        sim.request_stop()
        await asyncio.wait_for(run, 60)
