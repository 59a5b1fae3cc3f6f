"""`edge run --sim --fleet`: the simulated station with the whole fleet path beside it.

A Mosquitto broker in the state directory, the primary host (`FleetWatch`, recording into
``<state>/fleet.sqlite``) in the same process, and the station's ``[sparkplug]`` pointed at them:
what `make demo` shows a newcomer.  Without mosquitto installed the demo says so and runs without.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

from edge.fleet.bags import FleetBag
from edge.fleet.config import SparkplugSection
from edge.fleet.mosquitto import BrokerNotInstalled, Mosquitto
from edge.fleet.record import FleetRecord
from edge.fleet.watch import FleetWatch
from edge.log import get_logger

log = get_logger("fleet.demo")

HOST_ID = "edge-demo-host"


@dataclass
class DemoFleet:
    """The running broker and host; `section` is what the station's ``[sparkplug]`` becomes."""

    broker: Mosquitto
    watch: FleetWatch
    record_path: Path
    recorded: dict[str, int]  # new bags the host recorded, by edge node

    def section(self, base: SparkplugSection) -> SparkplugSection:
        return base.model_copy(
            update={"enabled": True, "broker": self.broker.url, "primary_host_id": HOST_ID}
        )

    async def settle(self, node: str, expected: int, timeout_s: float = 10.0) -> int:
        """Wait (up to ``timeout_s``) until the host recorded ``expected`` bags of ``node``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while loop.time() < deadline and self.recorded.get(node, 0) < expected:
            await asyncio.sleep(0.1)
        return self.recorded.get(node, 0)


@contextlib.asynccontextmanager
async def demo_fleet(state_dir: Path) -> AsyncIterator[DemoFleet | None]:
    """A broker and a primary host for the demo; None (and a warning) when mosquitto is missing."""
    try:
        broker = Mosquitto(state_dir / "broker")
    except BrokerNotInstalled as exc:
        log.warning("fleet_demo_skipped", why=str(exc))
        yield None
        return
    broker.start()
    record_path = state_dir / "fleet.sqlite"
    record = FleetRecord(record_path)
    recorded: dict[str, int] = {}

    def on_bag(bag: FleetBag, new: bool) -> None:
        if new:
            recorded[bag.edge_node_id] = recorded.get(bag.edge_node_id, 0) + 1

    watch = FleetWatch(broker.broker_settings(), HOST_ID, record, reconnect_initial_s=0.2, on_bag=on_bag)
    task = asyncio.ensure_future(watch.run())
    try:
        async with asyncio.timeout(10):
            await watch.online.wait()
        yield DemoFleet(broker, watch, record_path, recorded)
    finally:
        watch.stop()
        await asyncio.gather(task, return_exceptions=True)
        record.close()
        broker.stop()


__all__ = ["HOST_ID", "DemoFleet", "demo_fleet"]
