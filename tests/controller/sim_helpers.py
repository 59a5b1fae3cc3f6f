"""The real station on the simulated plant, with a PLC's scan, for tests that drive it by events."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from pathlib import Path

from edge.config import StationConfig
from edge.controller.sim_station import SimulatedStation
from edge.fieldbus.base import PeerHeartbeat, PeerSignal


@contextlib.asynccontextmanager
async def scanned_sim_station(
    state_dir: Path, cfg: StationConfig | None = None, *, start_hub: bool = False
) -> AsyncIterator[SimulatedStation]:
    """The station assembled on the simulated plant (no sockets unless ``start_hub``: the hub is
    not started), the plant running, and what a PLC writes every scan (registers 102..103) sent every
    0.1 s of its clock."""
    s = SimulatedStation(
        cfg or StationConfig(), bags=None, time_scale=0.0, state_dir=state_dir, measure_worker="thread"
    )
    await s.assemble()
    s.plant.publish()
    tasks = [asyncio.ensure_future(s.plant.run())]

    async def plc_scan() -> None:
        n = 0
        while True:
            n += 1
            s.station.handle_event(PeerHeartbeat(n, "test"))
            s.station.handle_event(PeerSignal("conveyor_running", int(s.plant.conveyor_running), "test"))
            await s.clock.sleep(0.1)

    tasks.append(asyncio.ensure_future(plc_scan()))
    if start_hub:
        await s.station.fieldbus.start()  # type: ignore[attr-defined]
    await s.station.start()
    try:
        yield s
    finally:
        await s.aclose()  # the station first, then what the assembly opened for it
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
