"""The primary host's MQTT shell: feeds `FleetHost` from the broker and carries out its actions.

* It connects as client ``<host id>`` with a persistent session (clean session off), so the broker
  queues the stations' QoS 1 messages while the host is away, and acknowledges each message only
  once it is handled (a bag: committed to the `FleetRecord`).  A host that stops or dies in between
  gets the message again, and the record keeps one copy.
* Its STATE (Sparkplug 3.0, 4.1.3): the will is ``{"online": false, "timestamp": T}``, retained,
  QoS 1, on ``spBv1.0/STATE/<host id>``; after CONNACK it subscribes ``spBv1.0/#`` and publishes
  ``{"online": true, "timestamp": T}`` the same way, T being the connect time (new for every
  connect).  A clean stop publishes the offline STATE before disconnecting; a STATE offline seen on
  its own topic while it is connected (an old session's will, delivered late) is answered by
  publishing online again.
* When the broker goes away it reconnects, waiting 0.5 s, doubling up to 10 s.
* It publishes NCMD ``Node Control/Rebirth`` when the host asks, at most once per node every 5 s
  (QoS 0, not retained, no seq: spec 3.0 asks none of an NCMD).

The record runs on a thread of its own (sqlite3, as the station journal); `FleetWatch` is meant
to run in-process too (a benchmark): see `FleetWatch.run`, `online`, `counters` and ``on_bag``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass

import aiomqtt

from edge.fleet.bags import FleetBag
from edge.fleet.config import BrokerSettings
from edge.fleet.host import Action, FleetHost, Log, NodeKey, RecordBag, RequestRebirth
from edge.fleet.metrics import REBIRTH
from edge.fleet.mqtt import MqttError, open_client, publish, subscribe
from edge.fleet.payload import Metric, Payload, encode
from edge.fleet.record import FleetRecord
from edge.fleet.topics import NAMESPACE, HostState, MessageType, TopicError, node_topic, state_topic
from edge.log import get_logger

log = get_logger("fleet.watch")

SUBSCRIPTION = f"{NAMESPACE}/#"

#: Called with every bag the host received, after the record has it: (bag, new in the record).
BagListener = Callable[[FleetBag, bool], None]


def backoff(initial_s: float, max_s: float) -> Iterator[float]:
    """The waits between reconnect attempts: ``initial_s``, doubling, never over ``max_s``."""
    delay = initial_s
    while True:
        yield min(delay, max_s)
        delay = min(delay * 2, max_s)


def wall_ms() -> int:
    return time.time_ns() // 1_000_000


@dataclass
class WatchCounters:
    """What the watch has done since it started (for the live table and a benchmark)."""

    messages: int = 0  # every MQTT message received
    bags: int = 0  # bag messages, copies included
    bags_new: int = 0  # bags the record did not have
    duplicates: int = 0  # copies of bags the record had
    rebirths_requested: int = 0  # NCMD Rebirth published
    rebirths_held: int = 0  # requests not sent: the node was asked less than the interval ago
    errors: int = 0  # messages the host could not read
    state_republished: int = 0  # STATE online published again after a stale offline one
    connected: bool = False
    connects: int = 0
    reconnects: int = 0  # connects after the first

    def as_json(self) -> dict[str, int | bool]:
        return asdict(self)


class FleetWatch:
    """The primary host on a broker.  ``await run()`` until `stop()`; one run per instance (a stop
    asked before `run` starts is kept).

    ``on_bag`` is called with each bag once the record has it (bag.received_ms is when its message
    arrived); ``clock_ms`` gives epoch milliseconds (receive times, STATE timestamps)."""

    def __init__(
        self,
        broker: BrokerSettings,
        host_id: str,
        record: FleetRecord,
        *,
        host: FleetHost | None = None,
        keepalive_s: int = 15,
        reconnect_initial_s: float = 0.5,
        reconnect_max_s: float = 10.0,
        rebirth_interval_s: float = 5.0,
        on_bag: BagListener | None = None,
        clock_ms: Callable[[], int] = wall_ms,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.broker = broker
        self.host_id = host_id
        self.record = record
        self.host = host if host is not None else FleetHost()
        self.counters = WatchCounters()
        #: Set while connected with STATE online published; cleared when the connection goes.
        self.online = asyncio.Event()
        #: Set when `run` ended because no message came for ``idle_timeout_s``.
        self.idle_expired = False
        self._keepalive_s = keepalive_s
        self._reconnect = (reconnect_initial_s, reconnect_max_s)
        self._rebirth_interval_s = rebirth_interval_s
        self._on_bag = on_bag
        self._clock_ms = clock_ms
        self._monotonic = monotonic
        self._state_topic = state_topic(host_id)
        self._stop = asyncio.Event()
        self._connect_ms = 0  # T of the current (or last) connection
        self._rebirth_at: dict[NodeKey, float] = {}
        self._last_activity = monotonic()
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None

    def __repr__(self) -> str:
        state = "online" if self.counters.connected else "offline"
        return f"<FleetWatch {self.host_id} {state} {self.broker.url}>"

    def stop(self) -> None:
        """Ask `run` to end: STATE offline, disconnect.  Safe from a signal handler."""
        self._stop.set()

    # -- the loop ---------------------------------------------------------------------------------

    async def run(self, *, idle_timeout_s: float | None = None) -> None:
        """Watch the broker until `stop` is called, or until no message came for ``idle_timeout_s``;
        reconnect whenever the broker goes away.  A `FleetRecordError` (the record cannot be
        written) ends it: the message stays unacknowledged, for the next run."""
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="fleet-record")
        self._last_activity = self._monotonic()
        watchdog = asyncio.create_task(self._idle_watch(idle_timeout_s)) if idle_timeout_s else None
        delays = backoff(*self._reconnect)
        failing = False
        try:
            while not self._stop.is_set():
                connects = self.counters.connects
                try:
                    await self._session(self._next_connect_ms())
                except MqttError as exc:
                    was_up = self.counters.connects > connects
                    if was_up:  # lost after a connect: the back-off starts again
                        delays = backoff(*self._reconnect)
                        failing = False
                    delay = next(delays)
                    event = "fleet_broker_lost" if was_up else "fleet_broker_unreachable"
                    # The first failure of a run of them is a warning; the retries are debug.
                    emit = log.debug if failing else log.warning
                    emit(event, broker=self.broker.url, error=str(exc), retry_in_s=delay)
                    failing = True
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(delay):
                            await self._stop.wait()
        finally:
            if watchdog is not None:
                watchdog.cancel()
            self._pool.shutdown(wait=True)

    def _next_connect_ms(self) -> int:
        """T for a new connection: now, and always later than the last one's."""
        self._connect_ms = max(self._clock_ms(), self._connect_ms + 1)
        return self._connect_ms

    async def _idle_watch(self, idle_s: float) -> None:
        while not self._stop.is_set():
            left = self._last_activity + idle_s - self._monotonic()
            if left <= 0:
                self.idle_expired = True
                log.info("fleet_idle", idle_s=idle_s, messages=self.counters.messages)
                self.stop()
                return
            await asyncio.sleep(left)

    async def _session(self, connect_ms: int) -> None:
        """One MQTT connection, from CONNACK until `stop` (returns) or the broker goes (MqttError)."""
        will = aiomqtt.Will(self._state_topic, HostState(False, connect_ms).encode(), qos=1, retain=True)
        client = open_client(
            self.broker,
            identifier=self.host_id,
            keepalive_s=self._keepalive_s,
            will=will,
            clean_session=False,
        )
        # PUBACK when a message has been handled, not when it arrives: a bag in aiomqtt's queue
        # when the host stops is delivered again.  aiomqtt does not expose paho's switch.
        client._client.manual_ack_set(True)
        async with client:
            self.counters.connected = True
            self.counters.connects += 1
            self.counters.reconnects = self.counters.connects - 1
            lost = False
            try:
                await subscribe(client, SUBSCRIPTION, qos=1)
                await self._publish_state(client, online=True)
                self.online.set()
                log.info(
                    "fleet_host_online",
                    broker=self.broker.url,
                    host_id=self.host_id,
                    timestamp=connect_ms,
                    reconnects=self.counters.reconnects,
                )
                await self._pump_until_stopped(client)
            except MqttError:
                lost = True
                raise
            finally:
                self.online.clear()
                self.counters.connected = False
                if not lost:
                    await self._say_offline(client)

    async def _publish_state(self, client: aiomqtt.Client, *, online: bool) -> None:
        state = HostState(online, self._connect_ms).encode()
        await publish(client, self._state_topic, state, qos=1, retain=True)

    async def _say_offline(self, client: aiomqtt.Client) -> None:
        """STATE offline before a clean disconnect (the will is only sent on an unclean one)."""
        try:
            async with asyncio.timeout(2.0):
                await self._publish_state(client, online=False)
        except (MqttError, TimeoutError) as exc:
            log.warning("fleet_host_offline_not_published", host_id=self.host_id, error=str(exc))
            return
        log.info("fleet_host_offline", host_id=self.host_id, timestamp=self._connect_ms)

    async def _pump_until_stopped(self, client: aiomqtt.Client) -> None:
        pump = asyncio.create_task(self._pump(client))
        stop = asyncio.create_task(self._stop.wait())
        try:
            await asyncio.wait({pump, stop}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            pump.cancel()
            stop.cancel()
            await asyncio.gather(pump, stop, return_exceptions=True)
        if not pump.cancelled() and (exc := pump.exception()) is not None:
            raise exc

    async def _pump(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            self._last_activity = self._monotonic()
            self.counters.messages += 1
            payload = message.payload if isinstance(message.payload, bytes | bytearray) else b""
            received_ms = self._clock_ms()
            topic = message.topic.value
            if topic == self._state_topic:
                await self._own_state(client, bytes(payload))
            else:
                actions = self.host.handle(topic, bytes(payload), received_ms)
                self.counters.errors = self.host.errors
                for action in actions:
                    await self._do(client, action)
            client._client.ack(message.mid, message.qos)

    async def _own_state(self, client: aiomqtt.Client, payload: bytes) -> None:
        try:
            state = HostState.decode(payload)
        except TopicError:
            return
        if not state.online:
            log.warning("fleet_state_republished", host_id=self.host_id, stale_timestamp=state.timestamp_ms)
            self.counters.state_republished += 1
            await self._publish_state(client, online=True)

    # -- actions ----------------------------------------------------------------------------------

    async def _do(self, client: aiomqtt.Client, action: Action) -> None:
        if isinstance(action, RecordBag):
            await self._record(action.bag)
        elif isinstance(action, RequestRebirth):
            await self._rebirth(client, action)
        else:
            _emit(action)

    async def _record(self, bag: FleetBag) -> None:
        assert self._pool is not None
        loop = asyncio.get_running_loop()
        new = await loop.run_in_executor(self._pool, self.record.add, bag)
        self.counters.bags += 1
        if new:
            self.counters.bags_new += 1
        else:
            self.counters.duplicates += 1
        if self._on_bag is not None:
            self._on_bag(bag, new)

    async def _rebirth(self, client: aiomqtt.Client, request: RequestRebirth) -> None:
        key = (request.group_id, request.edge_node_id)
        now = self._monotonic()
        last = self._rebirth_at.get(key)
        if last is not None and now - last < self._rebirth_interval_s:
            self.counters.rebirths_held += 1
            return
        self._rebirth_at[key] = now
        metric = Metric(REBIRTH.name, REBIRTH.datatype, True, alias=REBIRTH.alias)
        topic = node_topic(request.group_id, MessageType.NCMD, request.edge_node_id)
        await publish(client, topic, encode(Payload(self._clock_ms(), [metric])), qos=0, retain=False)
        self.counters.rebirths_requested += 1
        log.info("fleet_rebirth_requested", group_id=key[0], edge_node_id=key[1], why=request.why)


def _emit(entry: Log) -> None:
    getattr(log, entry.level)(entry.event, **dict(entry.fields))


__all__ = ["SUBSCRIPTION", "BagListener", "FleetWatch", "WatchCounters", "backoff", "wall_ms"]
