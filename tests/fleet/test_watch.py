"""The primary host on a real Mosquitto: STATE and its will, bags recorded once, rebirths, reconnects.

The fake node is a plain aiomqtt client sending messages built with the station's metric table.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import aiomqtt
import pytest

from edge.fleet.bags import FleetBag
from edge.fleet.config import parse_broker
from edge.fleet.host import FleetHost
from edge.fleet.mosquitto import Mosquitto
from edge.fleet.payload import decode
from edge.fleet.record import FleetRecord, FleetRecordError
from edge.fleet.topics import HostState, MessageType, state_topic
from edge.fleet.watch import FleetWatch, backoff
from tests.fleet.sparkplug_node import FakeNode, Message, report

ROOT = Path(__file__).resolve().parents[2]
HOST_ID = "fleet-test"


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


# -- helpers ------------------------------------------------------------------------------------------


async def until(cond: Callable[[], bool], timeout_s: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


def client(broker: Mosquitto, identifier: str, **kw: object) -> aiomqtt.Client:
    return aiomqtt.Client(
        "127.0.0.1",
        broker.port,
        identifier=identifier,
        protocol=aiomqtt.ProtocolVersion.V311,
        **kw,  # type: ignore[arg-type]
    )


async def send(c: aiomqtt.Client, *messages: Message) -> None:
    for topic, payload in messages:
        await c.publish(topic, payload, qos=1)


async def retained_state(broker: Mosquitto, host_id: str = HOST_ID) -> tuple[HostState, bool] | None:
    """The STATE a new subscriber gets (and whether it came retained), or None within 0.5 s."""
    async with client(broker, f"peek-{time.monotonic_ns()}") as c:
        await c.subscribe(state_topic(host_id), qos=1)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(0.5):
                async for msg in c.messages:
                    assert isinstance(msg.payload, bytes)
                    return HostState.decode(msg.payload), msg.retain
    return None


class Running:
    """A FleetWatch running in a task, with the bags it reported."""

    def __init__(self, watch: FleetWatch, task: asyncio.Task[None]) -> None:
        self.watch = watch
        self.task = task
        self.bags: list[tuple[FleetBag, bool]] = []


@contextlib.asynccontextmanager
async def watching(
    broker: Mosquitto, record: FleetRecord, *, host: FleetHost | None = None, stop: bool = True
) -> AsyncIterator[Running]:
    seen: list[tuple[FleetBag, bool]] = []
    watch = FleetWatch(
        parse_broker(broker.url),
        HOST_ID,
        record,
        host=host,
        keepalive_s=5,
        reconnect_initial_s=0.1,
        reconnect_max_s=0.5,
        on_bag=lambda bag, new: seen.append((bag, new)),
    )
    running = Running(watch, asyncio.create_task(watch.run()))
    running.bags = seen
    try:
        await asyncio.wait_for(watch.online.wait(), 10)
        yield running
    finally:
        if stop:
            watch.stop()
        with contextlib.suppress(FleetRecordError):  # a test that makes the record fail sees it itself
            await asyncio.wait_for(running.task, 10)


def keys(record: FleetRecord) -> list[tuple[str, int, bool]]:
    return [(b.journal, b.sequence, b.historical) for b in record.bags()]


# -- tests --------------------------------------------------------------------------------------------


def test_backoff_doubles_from_half_a_second_to_ten() -> None:
    delays = backoff(0.5, 10.0)
    assert [next(delays) for _ in range(8)] == [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0, 10.0]


@pytest.mark.anyio
async def test_state_is_online_retained_after_connect_and_offline_after_a_clean_stop(
    broker: Mosquitto, tmp_path: Path
) -> None:
    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        async with watching(broker, record) as running:
            got = await retained_state(broker)
            assert got is not None
            online, retained = got
            assert online.online and retained
            assert abs(online.timestamp_ms - time.time() * 1000) < 10_000
        assert running.task.done() and running.task.exception() is None
    got = await retained_state(broker)
    assert got is not None
    assert got == (HostState(False, online.timestamp_ms), True)  # the same T as its birth


@pytest.mark.anyio
async def test_bags_are_recorded_once_when_sent_twice_and_after_a_replay(
    broker: Mosquitto, tmp_path: Path
) -> None:
    node = FakeNode()
    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        async with client(broker, "node-station-1") as n:
            async with watching(broker, record) as running:
                bag2 = node.bag(report(2))
                await send(
                    n, node.nbirth(), node.dbirth(), node.bag(report(1)), bag2, bag2
                )  # bag2: redelivered
                await until(lambda: running.watch.counters.bags == 3, what="three bag messages")
                c = running.watch.counters
                assert (c.bags_new, c.duplicates) == (2, 1)
                assert [(b.sequence, new) for b, new in running.bags] == [(1, True), (2, True), (2, False)]
            # The host is away; its persistent session queues what the node sends.
            await send(n, node.bag(report(3)), node.bag(report(4)))
            # The node reconnects: a new birth, and its last bags again from store-and-forward.
            node.bd_seq += 1
            await send(n, node.nbirth(), *(node.bag(report(s), historical=True) for s in (2, 3, 4)))
            async with watching(broker, record, host=FleetHost()) as again:  # as if restarted
                await until(lambda: again.watch.counters.bags == 5, what="the queued bags")
                c = again.watch.counters
                assert (c.bags_new, c.duplicates) == (2, 3)
                row = again.watch.host.node(node.group, node.node)
                assert row is not None and row.online and row.bd_seq == 1 and row.bags == 3
        assert keys(record) == [(node.journal, s, False) for s in (1, 2, 3, 4)]


@pytest.mark.anyio
async def test_a_seq_gap_publishes_one_rebirth_command_per_interval(
    broker: Mosquitto, tmp_path: Path
) -> None:
    node = FakeNode()
    commands: list[bytes] = []

    async def listen(c: aiomqtt.Client) -> None:
        async for msg in c.messages:
            assert isinstance(msg.payload, bytes)
            commands.append(msg.payload)

    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        async with client(broker, "node-station-1") as n, watching(broker, record) as running:
            await n.subscribe(node.topic(MessageType.NCMD), qos=1)
            listener = asyncio.create_task(listen(n))
            await send(n, node.nbirth(), node.bag(report(1)), node.bag(report(2), seq=9))
            await until(lambda: len(commands) == 1, what="NCMD Rebirth")
            (metric,) = decode(commands[0]).metrics
            assert (metric.name, metric.value) == ("Node Control/Rebirth", True)
            await send(n, node.bag(report(3), seq=20))  # another gap at once: not asked again so soon
            await until(lambda: running.watch.counters.bags_new == 3, what="the third bag")
            c = running.watch.counters
            assert (c.rebirths_requested, c.rebirths_held, len(commands)) == (1, 1, 1)
            assert [b.sequence for b in record.bags()] == [1, 2, 3]  # the bags are kept
            listener.cancel()


@pytest.mark.anyio
async def test_the_host_reconnects_after_the_broker_restarts(broker: Mosquitto, tmp_path: Path) -> None:
    node = FakeNode()
    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        async with watching(broker, record) as running:
            first = await retained_state(broker)
            broker.restart()  # no persistence: sessions and retained messages are gone
            await until(lambda: running.watch.counters.reconnects == 1 and running.watch.online.is_set())
            second = await retained_state(broker)
            assert first is not None and second is not None and second[0].online
            assert second[0].timestamp_ms > first[0].timestamp_ms  # a new T for the new connection
            async with client(broker, "node-station-1") as n:
                await send(n, node.nbirth(), node.bag(report(1)))
                await until(lambda: running.watch.counters.bags_new == 1, what="the bag after the restart")


@pytest.mark.anyio
async def test_a_bag_the_record_could_not_take_comes_again(broker: Mosquitto, tmp_path: Path) -> None:
    class FullDisk(FleetRecord):
        def add(self, bag: FleetBag) -> bool:
            if bag.sequence == 2:
                raise FleetRecordError(f"{self.path}: cannot record bag 2 (database or disk is full)")
            return super().add(bag)

    node = FakeNode()
    path = tmp_path / "fleet.sqlite"
    async with client(broker, "node-station-1") as n:
        with FullDisk(path) as full:
            async with watching(broker, full, stop=False) as running:
                await send(n, node.nbirth(), node.bag(report(1)), node.bag(report(2)), node.bag(report(3)))
                with pytest.raises(FleetRecordError, match="disk is full"):
                    await asyncio.wait_for(running.task, 10)
            assert keys(full) == [(node.journal, 1, False)]
        got = await retained_state(broker)
        assert got is not None and not got[0].online  # it said goodbye
        with FleetRecord(path) as record:
            async with watching(broker, record) as again:
                await until(lambda: again.watch.counters.bags_new == 2, what="bags 2 and 3 again")
            assert [b.sequence for b in record.bags()] == [1, 2, 3]


# -- the command, in a process of its own -------------------------------------------------------------


def _start_cli(broker: Mosquitto, tmp_path: Path, *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "edge", "fleet", "watch", "--broker", broker.url, "--host-id", HOST_ID]
    return subprocess.Popen(
        [*cmd, "--db", str(tmp_path / "fleet.sqlite"), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


async def _wait_online(broker: Mosquitto, proc: subprocess.Popen[str]) -> HostState:
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        got = await retained_state(broker)
        if got is not None and got[0].online:
            return got[0]
        await asyncio.sleep(0.1)
    raise AssertionError("the watch never said it is online")


@pytest.mark.anyio
async def test_killed_watch_leaves_its_will_and_prints_json_lines(broker: Mosquitto, tmp_path: Path) -> None:
    proc = _start_cli(broker, tmp_path, "--json-lines")
    try:
        online = await _wait_online(broker, proc)
        node = FakeNode()
        async with client(broker, "node-station-1") as n:
            await send(n, node.nbirth(), node.bag(report(1)), node.bag(report(1)), node.bag(report(2)))
        assert proc.stdout is not None
        lines = [await asyncio.to_thread(proc.stdout.readline) for _ in range(2)]
        assert [json.loads(line)["sequence"] for line in lines] == [1, 2]  # the copy is not printed
        assert json.loads(lines[0])["edge_node_id"] == node.node
        async with client(broker, "observer") as obs:
            await obs.subscribe(state_topic(HOST_ID), qos=1)
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            async with asyncio.timeout(10):
                async for msg in obs.messages:
                    assert isinstance(msg.payload, bytes)
                    state = HostState.decode(msg.payload)
                    if not state.online:
                        break
        assert state == HostState(False, online.timestamp_ms)  # the will, with its birth's T
        assert await retained_state(broker) == (state, True)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


@pytest.mark.anyio
async def test_sigterm_stops_the_watch_cleanly(broker: Mosquitto, tmp_path: Path) -> None:
    proc = _start_cli(broker, tmp_path)
    try:
        online = await _wait_online(broker, proc)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert f"{broker.url} not connected: " in out  # the closing plain lines (stdout is no TTY)
        assert '"event": "fleet_host_offline"' in err
        assert await retained_state(broker) == (HostState(False, online.timestamp_ms), True)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_once_idle_exits_when_nothing_comes(broker: Mosquitto, tmp_path: Path) -> None:
    t0 = time.monotonic()
    proc = _start_cli(broker, tmp_path, "--once-idle", "0.5", "--json-lines")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert out == "" and '"event": "fleet_idle"' in err
    assert time.monotonic() - t0 < 20
    export = subprocess.run(
        [sys.executable, "-m", "edge", "fleet", "export", "--csv", "--db", str(tmp_path / "fleet.sqlite")],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        check=True,
    )
    assert export.stdout.startswith("group_id,edge_node_id,journal,sequence,")
    assert export.stdout.count("\n") == 1  # only the header
