"""The simulated station at time scale 0 repeats itself: the same seed gives the same bags, the same
captures and the same results however fast the machine under it runs.

Virtual time stands still while real work runs (`edge.clock.VirtualClock.hold`).  Where a wait on
real work was not held, the line's timeline took the machine's speed in: a bag arrived later in
virtual seconds on a busy machine, the camera's frames fell at another phase of the rail's ringing,
the encoder's noise was drawn at other reads, and a 500-bag soak ended with 326 to 332 bags ok from
one run to the next.  Here one run is slowed where the station and the simulator wait on real work
(the bag's truth meshed in a thread, the worker told a bag begins, the PLC's connects: at the start
and after a planned disconnect), through an e-stop and the PLC's outage: its results must not move."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

import edge.controller.measure as measure
import edge.controller.sim_plant as sim_plant
from edge.config import StationConfig
from edge.controller.bench_common import results_digest
from edge.controller.fault_plan import parse_faults
from edge.controller.journal import JournalDb
from edge.controller.sim_station import SimulatedStation
from edge.fieldbus.sim import SimulatedPlc

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(240)]

BAGS = 4
SLOW_S = 0.25  # real seconds added to each wait: many of the line's virtual ticks


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _slowed(fn: Callable[..., Any]) -> Callable[..., Any]:
    def slow(*args: Any, **kwargs: Any) -> Any:
        time.sleep(SLOW_S)
        return fn(*args, **kwargs)

    return slow


def _slow_connects(new_client: Callable[[SimulatedPlc], Any]) -> Callable[[SimulatedPlc], Any]:
    def make(plc: SimulatedPlc) -> Any:
        client = new_client(plc)
        connect = client.connect

        async def slow_connect() -> bool:
            await asyncio.sleep(SLOW_S)  # real seconds: a slow network, or a busy machine
            return bool(await connect())

        client.connect = slow_connect
        return client

    return make


async def _results(state_dir: Path) -> tuple[list[tuple[Any, ...]], str]:
    cfg = StationConfig.model_validate({"sim": {"render": "thread"}})
    sim = SimulatedStation(
        cfg, bags=BAGS, faults=parse_faults("plc-disconnect@2,estop@3", BAGS), seed=3, time_scale=0.0,
        modbus_port=_free_port(), opcua_port=_free_port(), state_dir=state_dir, measure_worker="thread",
    )  # fmt: skip
    await sim.run()
    db = JournalDb(state_dir / cfg.journal.file)
    try:
        records = db.history()
    finally:
        db.close()
    out = []
    for r in records:
        res = r.result
        sigma = (
            tuple(round(getattr(res.quality, k).uncertainty_mm, 6) for k in ("length", "width", "height"))
            if res.quality is not None
            else None
        )
        out.append((r.sequence, res.status, res.reason, res.length_mm, res.width_mm, res.height_mm,
                    res.cycle_time_ms, sigma))  # fmt: skip
    return out, results_digest(records)  # as `edge bench soak` reports it


async def test_a_slower_machine_gives_the_same_bags_and_results(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fast, fast_digest = await _results(tmp_path / "fast")
    monkeypatch.setattr(sim_plant, "scene_truth", _slowed(sim_plant.scene_truth))
    monkeypatch.setattr(measure, "begin_in_worker", _slowed(measure.begin_in_worker))
    monkeypatch.setattr(SimulatedPlc, "_new_client", _slow_connects(SimulatedPlc._new_client))
    slow, slow_digest = await _results(tmp_path / "slow")
    assert len(fast) == BAGS
    assert any(row[1].value == "ok" for row in fast)  # bags were measured, not only refused
    assert any(row[1].value == "failed" for row in fast)  # the e-stop's bag
    # Each bag's sizes, its 1-sigma figures (to a micrometre: numpy's sums may differ in their last
    # bits with the arrays' alignment) and its cycle time in virtual milliseconds.
    assert slow == fast
    assert slow_digest == fast_digest
