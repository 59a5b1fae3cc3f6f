"""The primary host and the station's real edge node on one Mosquitto: the contract end to end.

The node waits for this host's STATE, births, forwards its journal; the host records every bag
once with no seq gap, and a node that was born before the host came is asked to rebirth.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from edge.fieldbus.base import StationStatus
from edge.fleet.host import FleetHost
from edge.fleet.record import FleetRecord
from edge.fleet.watch import FleetWatch
from edge.packml import State
from tests.fleet.nodes import journal_bag, running_node, until

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(60)]

HOST_ID = "edge-fleet"
NODE = "line-1"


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
        async with running_node(tmp_path, broker, NODE, primary_host_id=HOST_ID) as (node, journal):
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
        async with running_node(tmp_path, broker, NODE) as (
            node,
            journal,
        ):  # no primary host: it births at once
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
