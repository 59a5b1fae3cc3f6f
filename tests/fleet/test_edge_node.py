"""The edge node's shell against a real Mosquitto: store-and-forward from a real journal, a broker
that goes away, a primary host that goes offline, Rebirth, TLS.  The station side never waits."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from edge.controller.journal import Journal
from edge.fieldbus.base import StationStatus
from edge.fleet import metrics as mx
from edge.fleet.mosquitto import Mosquitto
from edge.fleet.mqtt import open_client
from edge.fleet.payload import DataType, Metric, Payload, decode, encode
from edge.fleet.topics import HostState, Topic, state_topic
from edge.packml import State
from tests.fleet.conftest import STATION_PASSWORD, STATION_USER
from tests.fleet.nodes import journal_bag, running_node, until

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(60)]


@dataclass
class Seen:
    """What a subscriber to spBv1.0/# received."""

    messages: list[tuple[Topic | str, Payload | bytes]] = field(default_factory=list)

    def types(self) -> list[str]:
        return [t.message_type.value for t, _ in self.messages if isinstance(t, Topic)]

    def bags(self) -> list[tuple[int, bool]]:
        """(sequence, historical) of every bag, in arrival order."""
        out = []
        for t, p in self.messages:
            if isinstance(t, Topic) and isinstance(p, Payload):
                seq = [m for m in p.metrics if m.alias == mx.BAG_SEQUENCE.alias and m.value is not None]
                if seq:
                    out.append((int(seq[0].value), seq[0].is_historical))  # type: ignore[arg-type]
        return out


@contextlib.asynccontextmanager
async def subscriber(broker: Mosquitto) -> AsyncIterator[Seen]:
    seen = Seen()
    async with open_client(
        broker.broker_settings(), identifier=f"sub-{time.monotonic_ns()}", keepalive_s=10
    ) as c:
        await c.subscribe("spBv1.0/#", qos=1)

        async def read() -> None:
            async for m in c.messages:
                raw = m.payload if isinstance(m.payload, bytes) else b""
                topic = str(m.topic)
                if topic.startswith("spBv1.0/STATE/"):
                    seen.messages.append((topic, raw))
                elif "CMD/" not in topic:  # the tests' own commands, garbage included, are not the node's
                    seen.messages.append((Topic.parse(topic), decode(raw)))

        task = asyncio.ensure_future(read())
        try:
            yield seen
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)


async def test_results_journalled_before_the_link_go_as_historical_then_new_ones_live(
    tmp_path: Path, broker: Mosquitto
) -> None:
    journal = Journal(tmp_path / "journal.sqlite3")
    await journal.open()
    for _ in range(5):
        await journal_bag(journal)
    await journal.aclose()
    async with subscriber(broker) as seen, running_node(tmp_path, broker) as (node, journal):
        await until(lambda: len(seen.bags()) == 5)
        assert seen.types()[:2] == ["NBIRTH", "DBIRTH"]
        assert seen.bags() == [(s, True) for s in range(1, 6)]
        await until(lambda: node.backlog == 0)
        assert await journal.unforwarded_count() == 0
        seq = await journal_bag(journal)
        await until(lambda: (seq, False) in seen.bags())
        _t, p = next(
            (t, p) for t, p in reversed(seen.messages) if isinstance(p, Payload) and len(p.metrics) > 5
        )
        values = {m.alias: m.value for m in p.metrics}  # type: ignore[union-attr]
        assert values[mx.BAG_LENGTH.alias] == 600.5 and values[mx.BAG_JOURNAL.alias] == node.node.journal_id
        assert node.link_status()["state"] == "online"
        # Seq runs on from the birth with no gap, over births, data and bags.
        seqs = [p.seq for _, p in seen.messages if isinstance(p, Payload)]
        assert seqs == list(range(len(seqs)))


async def test_a_broker_outage_holds_results_in_the_journal_and_loses_none(
    tmp_path: Path, broker: Mosquitto
) -> None:
    async with running_node(tmp_path, broker) as (node, journal):
        await until(lambda: node.link_status()["state"] == "online")
        first = await journal_bag(journal)
        await until(lambda: node.backlog == 0)
        broker.kill()
        await until(lambda: node.link_status()["state"] == "offline")
        t0 = time.perf_counter()
        held = [await journal_bag(journal) for _ in range(4)]
        node.set_status(StationStatus(state=State.EXECUTE))
        assert time.perf_counter() - t0 < 1.0, "the station does not wait for MQTT"
        status = node.link_status()
        assert status["backlog"] == 4 and status["last_error"]
        assert await journal.unforwarded_count() == 4
        broker.restart()
        async with subscriber(broker) as seen:
            await until(lambda: {s for s, _ in seen.bags()} >= set(held), 15)
            assert [s for s, h in seen.bags() if h and s in held] == held, "in order, as historical"
            await until(lambda: node.backlog == 0)
        assert await journal.unforwarded_count() == 0
        assert node.link_status()["sessions"] >= 2 and first not in held


async def test_nothing_is_born_while_the_primary_host_is_offline(tmp_path: Path, broker: Mosquitto) -> None:
    settings = broker.broker_settings()
    async with (
        subscriber(broker) as seen,
        running_node(tmp_path, broker, primary_host_id="scada") as (node, journal),
    ):
        await until(lambda: node.link_status()["state"] == "waiting_host")
        await journal_bag(journal)
        await asyncio.sleep(0.3)
        assert seen.types() == [] and node.backlog == 1
        async with open_client(settings, identifier="scada", keepalive_s=10) as host:
            ts = int(time.time() * 1000)
            await host.publish(state_topic("scada"), HostState(True, ts).encode(), qos=1, retain=True)
            await until(lambda: len(seen.bags()) == 1)
            assert seen.types()[:2] == ["NBIRTH", "DBIRTH"] and seen.bags() == [(1, True)]
            # Offline: NDEATH, and results stay in the journal until the host is back.
            await host.publish(state_topic("scada"), HostState(False, ts).encode(), qos=1, retain=True)
            await until(lambda: "NDEATH" in seen.types())
            await until(lambda: node.link_status()["state"] == "waiting_host")
            held = await journal_bag(journal)
            await asyncio.sleep(0.3)
            assert held not in {s for s, _ in seen.bags()}
            await host.publish(state_topic("scada"), HostState(True, ts + 1).encode(), qos=1, retain=True)
            await until(lambda: (held, True) in seen.bags())
            assert seen.types().count("NBIRTH") == 2


async def test_rebirth_is_honoured_and_other_commands_refused(tmp_path: Path, broker: Mosquitto) -> None:
    async with subscriber(broker) as seen, running_node(tmp_path, broker) as (node, _):
        await until(lambda: seen.types()[:2] == ["NBIRTH", "DBIRTH"])
        async with open_client(broker.broker_settings(), identifier="cmd", keepalive_s=10) as c:
            ncmd = "spBv1.0/plant/NCMD/line-1"
            await c.publish(ncmd, encode(Payload(1, [Metric("PackML/State", DataType.INT32, 8)])), qos=1)
            await c.publish(
                "spBv1.0/plant/DCMD/line-1/Rig",
                encode(Payload(1, [Metric("Angle", DataType.DOUBLE, 9.0)])),
                qos=1,
            )
            await c.publish(ncmd, b"garbage", qos=1)
            await until(lambda: node.node.refused_commands == 3)
            await c.publish(
                ncmd, encode(Payload(1, [Metric("Node Control/Rebirth", DataType.BOOLEAN, True)])), qos=1
            )
            await until(lambda: seen.types().count("NBIRTH") == 2)
        births = [p for t, p in seen.messages if isinstance(t, Topic) and t.message_type.value == "NBIRTH"]
        assert [p.seq for p in births] == [0, 0]  # type: ignore[union-attr]
        bd = [{m.name: m.value for m in p.metrics}["bdSeq"] for p in births]  # type: ignore[union-attr]
        assert bd[0] == bd[1], "a rebirth keeps the session's bdSeq"


async def test_a_clean_stop_sends_the_ndeath(tmp_path: Path, broker: Mosquitto) -> None:
    async with subscriber(broker) as seen:
        async with running_node(tmp_path, broker):
            await until(lambda: "DBIRTH" in seen.types())
        await until(lambda: "NDEATH" in seen.types())
        assert seen.types()[-2:] == ["DDEATH", "NDEATH"]


async def test_over_tls_with_a_password(tmp_path: Path, tls_broker: Mosquitto) -> None:
    assert tls_broker.tls is not None
    ca = str(tls_broker.tls.ca_cert)
    async with running_node(
        tmp_path, tls_broker, ca_file=ca, username=STATION_USER, password=STATION_PASSWORD
    ) as (
        node,
        journal,
    ):
        await until(lambda: node.link_status()["state"] == "online")
        await journal_bag(journal)
        await until(lambda: node.forwarded == 1)
    async with running_node(
        tmp_path / "wrong", tls_broker, ca_file=ca, username=STATION_USER, password="wrong"
    ) as (
        node,
        _,
    ):
        await until(lambda: node.link_status()["last_error"] is not None)
        assert node.link_status()["state"] == "offline"
        assert (
            "authoriz" in node.link_status()["last_error"].lower()
            or "password" in node.link_status()["last_error"].lower()
        )


async def test_a_broker_that_stays_away_is_logged_at_once_then_boundedly(tmp_path: Path) -> None:
    from structlog.testing import capture_logs

    from edge.config import StationConfig
    from edge.controller.fleet_link import JournalResults
    from edge.fleet.config import sparkplug_settings
    from edge.fleet.edge_node import SparkplugEdgeNode
    from edge.fleet.mosquitto import free_port

    journal = Journal(tmp_path / "journal.sqlite3")
    await journal.open()
    section = StationConfig.model_validate(
        {"sparkplug": {"enabled": True, "broker": f"mqtt://127.0.0.1:{free_port()}",
                       "reconnect_initial_s": 0.02, "reconnect_max_s": 0.02}}
    ).sparkplug  # fmt: skip
    node = SparkplugEdgeNode(sparkplug_settings(section, "line-1"), JournalResults(journal))
    with capture_logs() as logs:
        task = asyncio.ensure_future(node.run())
        await asyncio.sleep(1.0)  # about 40 attempts at a dead port
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    await journal.aclose()
    lost = [e for e in logs if e["event"] == "sparkplug_disconnected"]
    assert len(lost) == 1 and lost[0]["log_level"] == "warning"  # not one line per retry
    assert node.last_error is not None and node._repeats.held_back("sparkplug_disconnected") >= 5
