"""The station with ``[sparkplug]`` on and no broker there: MQTT trouble never stalls the cycle or
the PLC, the results wait in the journal, and the link's state shows in `edge status` and on OPC UA."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua

from edge.config import StationConfig
from edge.controller.journal import JournalDb
from edge.controller.sim_station import SimulatedStation
from edge.fieldbus.opcua_model import MODEL_URI
from edge.fleet.mosquitto import free_port

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(240)]


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


async def test_no_broker_no_stall_the_results_wait_in_the_journal(tmp_path: Path) -> None:
    dead = free_port()  # nothing listens here
    cfg = StationConfig.model_validate(
        {"sparkplug": {"enabled": True, "broker": f"mqtt://127.0.0.1:{dead}", "reconnect_max_s": 0.5}}
    )
    sim = SimulatedStation(cfg, bags=2, seed=3, time_scale=0.0, modbus_port=free_port(),
                           opcua_port=free_port(), state_dir=tmp_path)  # fmt: skip
    seen: dict[str, Any] = {}

    async def read() -> None:
        station = sim.station
        seen["status"] = station.status()["sparkplug"]
        seen["bus"] = station.station_status()
        url = sim.opcua_url
        assert url is not None
        async with Client(url, timeout=5) as c:
            ns = await c.get_namespace_index(MODEL_URI)
            fleet = c.get_node(ua.NodeId("Fleet", ns))
            backlog = await fleet.get_child([f"{ns}:Backlog"])
            # The nodes follow the station's status refresh (`status_period_s`), which a loaded machine
            # may run a little after the last bag: the backlog is read until it settles.
            for _ in range(50):
                seen["ua_backlog"] = await backlog.read_value()
                if seen["ua_backlog"] == 2:
                    break
                await asyncio.sleep(0.1)
            seen["ua_state"] = await (await fleet.get_child([f"{ns}:SparkplugState"])).read_value()

    summary = await sim.run(on_done=read)
    # The PLC got both results, acknowledged, as with no MQTT at all.
    assert summary.journal_counts["pending"] == 0 and summary.journal_counts["unacked"] == 0
    assert len(summary.rows) == 2 and all(r.acked for r in summary.rows)
    link = seen["status"]
    assert link["state"] == "offline" and link["backlog"] == 2
    assert link["last_error"] and link["broker"] == f"mqtt://127.0.0.1:{dead}"
    assert seen["bus"].sparkplug_state == "offline" and seen["bus"].sparkplug_backlog == 2
    assert seen["ua_state"] == "offline" and seen["ua_backlog"] == 2
    db = JournalDb(tmp_path / cfg.journal.file)
    try:
        assert db.unforwarded_count() == 2, "held for the broker's return"
    finally:
        db.close()


async def test_with_sparkplug_off_the_status_says_disabled(tmp_path: Path) -> None:
    sim = SimulatedStation(StationConfig(), bags=1, seed=3, time_scale=0.0, modbus_port=free_port(),
                           opcua_port=free_port(), state_dir=tmp_path)  # fmt: skip
    seen: dict[str, Any] = {}

    async def read() -> None:
        seen["status"] = sim.station.status()["sparkplug"]

    await sim.run(on_done=read)
    assert seen["status"] == {"state": "disabled"}
