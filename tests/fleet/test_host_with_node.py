"""The primary host and the station's real edge node on one Mosquitto: the contract end to end.

The node waits for this host's STATE, births, forwards its journal; the host records every bag
once with no seq gap, and a node that was born before the host came is asked to rebirth.  Skipped
where the edge node (`edge.fleet.edge_node`) is not there yet.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest

from edge.controller.journal import Journal
from edge.fieldbus.base import StationStatus
from edge.fleet.config import SparkplugSection, sparkplug_settings
from edge.fleet.host import FleetHost
from edge.fleet.record import FleetRecord
from edge.fleet.watch import FleetWatch
from edge.packml import State
from edge.results import BagResult, ResultStatus

# Taken this way, not imported, so the file lints the same before and after the node is merged.
edge_node = pytest.importorskip("edge.fleet.edge_node")
fleet_link = pytest.importorskip("edge.controller.fleet_link")

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(60)]

HOST_ID = "edge-fleet"
NODE = "line-1"
OK = BagResult(
    ResultStatus.OK, length_mm=600.5, width_mm=400.25, height_mm=200.0, volume_l=48.0, cycle_time_ms=900
)


async def until(cond: Callable[[], bool], timeout_s: float = 15.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


async def journal_bag(journal: Journal) -> int:
    seq = await journal.record_arrival("test")
    await journal.finalise(seq, OK)
    return seq


@contextlib.asynccontextmanager
async def station(tmp_path: Path, broker: Any, **fields: object) -> AsyncIterator[tuple[Any, Journal]]:
    journal = Journal(tmp_path / "journal.sqlite3")
    await journal.open()
    section = SparkplugSection(
        enabled=True,
        broker=broker.url,
        group_id="plant",
        reconnect_initial_s=0.1,
        reconnect_max_s=0.3,
        **fields,
    )  # type: ignore[arg-type]
    node = edge_node.SparkplugEdgeNode(sparkplug_settings(section, NODE), fleet_link.JournalResults(journal))
    journal.on_final(lambda rec: node.result_final(rec.status))  # type: ignore[arg-type]
    task = asyncio.ensure_future(node.run())
    try:
        yield node, journal
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await journal.aclose()


@contextlib.asynccontextmanager
async def host(broker: Any, record: FleetRecord) -> AsyncIterator[FleetWatch]:
    watch = FleetWatch(broker.broker_settings(), HOST_ID, record, host=FleetHost(), reconnect_initial_s=0.1)
    task = asyncio.ensure_future(watch.run())
    try:
        await asyncio.wait_for(watch.online.wait(), 10)
        yield watch
    finally:
        watch.stop()
        await asyncio.wait_for(task, 10)


def recorded(record: FleetRecord) -> list[tuple[int, bool]]:
    return [(b.sequence, b.historical) for b in record.bags()]


async def test_every_bag_of_a_real_node_is_recorded_once_across_a_host_restart(
    tmp_path: Path, broker: Any
) -> None:
    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        async with station(tmp_path, broker, primary_host_id=HOST_ID) as (node, journal):
            for _ in range(3):  # journalled before any host was there
                await journal_bag(journal)
            async with host(broker, record) as watch:
                await until(lambda: watch.counters.bags_new == 3, what="the journalled bags")
                live = await journal_bag(journal)
                await until(lambda: watch.counters.bags_new == 4, what="the live bag")
                row = watch.host.node("plant", NODE)
                assert row is not None and row.online and row.journal == node.node.journal_id
                assert (row.gaps, row.errors, watch.counters.rebirths_requested) == (0, 0, 0)
                assert row.rig_online and row.last_bag is not None and row.last_bag.sequence == live
            # The host is away: its STATE offline ends the node's session; results stay journalled.
            await until(lambda: node.link_status()["state"] == "waiting_host", what="the node to wait")
            held = [await journal_bag(journal) for _ in range(2)]
            async with host(broker, record) as watch:
                await until(lambda: watch.counters.bags_new == 2, what="the held bags")
                await until(lambda: node.backlog == 0, what="the node's backlog")
                row = watch.host.node("plant", NODE)
                assert row is not None and row.online and row.gaps == 0 and row.errors == 0
                assert watch.counters.duplicates >= 1  # the node re-sends its last bags at a birth
        assert recorded(record) == [
            (1, True),
            (2, True),
            (3, True),
            (live, False),
            *((s, True) for s in held),
        ]
        assert record.bags()[0].length_mm == 600.5 and record.bags()[0].journal == node.node.journal_id


async def test_a_node_born_before_the_host_came_is_asked_to_rebirth(tmp_path: Path, broker: Any) -> None:
    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        async with station(tmp_path, broker) as (node, journal):  # no primary host: it births at once
            await until(lambda: node.link_status()["state"] == "online", what="the node online")
            async with host(broker, record) as watch:
                node.set_status(StationStatus(state=State.EXECUTE, ready=True))  # NDATA the host cannot read
                await until(lambda: watch.counters.rebirths_requested == 1, what="a rebirth request")
                await until(
                    lambda: (r := watch.host.node("plant", NODE)) is not None and r.online, what="rebirth"
                )
                await journal_bag(journal)
                await until(lambda: watch.counters.bags_new >= 1, what="a bag")
                row = watch.host.node("plant", NODE)
                assert row is not None and row.state == "Execute" and row.births == 1
