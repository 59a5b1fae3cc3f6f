"""A real edge node on a real journal, for the tests that need one running (`running_node`)."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

from edge.controller.fleet_link import JournalResults, feed_from
from edge.controller.journal import Journal
from edge.fleet.config import SparkplugSection, sparkplug_settings
from edge.fleet.edge_node import SparkplugEdgeNode
from edge.fleet.mosquitto import Mosquitto
from edge.results import BagResult, ResultStatus

OK = BagResult(
    ResultStatus.OK, length_mm=600.5, width_mm=400.25, height_mm=200.0, volume_l=48.0, cycle_time_ms=12000
)


async def until(cond: Callable[[], bool], timeout_s: float = 15.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


async def journal_bag(journal: Journal, result: BagResult = OK) -> int:
    """A bag arrives and its result is made final, as the cycle does it."""
    seq = await journal.record_arrival("test")
    await journal.finalise(seq, result)
    return seq


@contextlib.asynccontextmanager
async def running_node(
    tmp_path: Path, broker: Mosquitto, node_id: str = "line-1", **fields: object
) -> AsyncIterator[tuple[SparkplugEdgeNode, Journal]]:
    """The station's edge node on ``broker`` over a journal in ``tmp_path``, wired as the station
    wires it (`feed_from`); ``fields`` go into its ``[sparkplug]`` section."""
    journal = Journal(tmp_path / "journal.sqlite3")
    await journal.open()
    section = SparkplugSection.model_validate(
        {"enabled": True, "broker": broker.url, "group_id": "plant", "reconnect_initial_s": 0.1,
         "reconnect_max_s": 0.3, **fields}
    )  # fmt: skip
    node = SparkplugEdgeNode(sparkplug_settings(section, node_id), JournalResults(journal))
    feed_from(journal, node)
    task = asyncio.ensure_future(node.run())
    try:
        yield node, journal
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await journal.aclose()
