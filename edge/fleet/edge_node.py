"""The edge node's asyncio shell: one MQTT session after another, and store-and-forward from the
journal.  The pure `edge.fleet.node.EdgeNode` decides every message; this module moves them.

* One task (the session's *actor*) owns the `EdgeNode` and is the only one that publishes, so the
  messages leave in the order their ``seq`` was given; a second task only reads the session's
  incoming messages (commands, the host's STATE) into the actor's inbox.
* Store-and-forward: the journal records which results the broker has (`ResultStore`).  Whenever
  the node is born it re-sends the last ``resend_last`` results (a broker that died may have held
  them in memory), then every result the broker has not had, oldest first, ``max_inflight`` at a
  time, each marked forwarded when its PUBACK returns; then it publishes each new result as it is
  journalled.  A result that became final before the current birth goes as historical
  (``is_historical``, with its own timestamps).  Nothing else is queued in memory: a restart, a
  broker outage or an offline primary host leaves the results in the journal, and nothing is lost.
* The station never waits for MQTT: `set_status` and `result_final` only note what changed and
  wake the actor; a session that fails is logged and retried with backoff, forever.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Sequence
from typing import Any, Protocol

import aiomqtt

from edge.errors import EdgeError
from edge.fieldbus.base import StationStatus
from edge.fleet.config import SparkplugSettings
from edge.fleet.metrics import BagReport, Counters
from edge.fleet.mqtt import MqttError, open_client, publish, subscribe
from edge.fleet.node import Action, Disconnect, EdgeNode, Phase
from edge.fleet.topics import is_state_topic
from edge.log import RepeatLimiter, get_logger
from edge.results import ResultStatus

log = get_logger("fleet.node")

LOST_LOG_EVERY_S = 60.0  # `sparkplug_disconnected` while the broker stays away


def wall_ms() -> int:
    """Sparkplug timestamps are UTC milliseconds (never the station's scaled simulation clock)."""
    return int(time.time() * 1000)


class ResultStore(Protocol):
    """The journal as store-and-forward needs it (`edge.controller.fleet_link.JournalResults`)."""

    @property
    def journal_id(self) -> str: ...

    async def next_bd_seq(self) -> int: ...

    async def counters(self) -> Counters: ...

    async def unforwarded(self, limit: int) -> list[BagReport]: ...

    async def last_forwarded(self, count: int) -> list[BagReport]: ...

    async def mark_forwarded(self, sequences: Sequence[int]) -> int: ...

    async def unforwarded_count(self) -> int: ...


class _EndSession(Exception):
    """The node ends its session on purpose (the primary host went offline)."""


class SparkplugEdgeNode:
    """Runs the station's Sparkplug session (`run`) until cancelled; see the module docstring."""

    def __init__(self, settings: SparkplugSettings, store: ResultStore) -> None:
        self.settings = settings
        self.store = store
        self.node = EdgeNode(settings, journal_id="")  # the journal's id once it is open (`run`)
        self._kick = asyncio.Event()
        self._inbox: list[tuple[str, bytes]] = []
        self._counts: list[ResultStatus] = []
        self._status: StationStatus | None = None
        self._status_given: StationStatus | None = None
        self._dirty = True  # the journal may hold results to forward
        self._resend_due = False
        self.backlog = 0
        self.forwarded = 0
        self.resent = 0
        self.sessions = 0
        self.last_error: str | None = None
        self._client: aiomqtt.Client | None = None
        # A broker away for hours: its first loss at once, then a line a minute, not one a retry.
        self._repeats = RepeatLimiter(every_s=LOST_LOG_EVERY_S)

    def __repr__(self) -> str:
        return (
            f"<SparkplugEdgeNode {self.settings.broker.url} {self.node.phase.value} backlog={self.backlog}>"
        )

    # -- what the station calls (never blocks) ------------------------------------------------------

    def set_status(self, status: StationStatus) -> None:
        self._status = status
        self._kick.set()

    def result_final(self, status: ResultStatus) -> None:
        """A result became final in the journal: count it and forward it."""
        self._counts.append(status)
        self.backlog += 1
        self._dirty = True
        self._kick.set()

    def link_status(self) -> dict[str, Any]:
        """For `edge status`, OPC UA and the logs."""
        s = self.settings
        return {
            "state": self.node.phase.value,
            "broker": s.broker.url,
            "group_id": s.group_id,
            "edge_node_id": s.edge_node_id,
            "primary_host_id": s.primary_host_id,
            "host_online": self.node.host_online,
            "bd_seq": self.node.bd_seq if self.node.bd_seq >= 0 else None,
            "backlog": self.backlog,
            "forwarded": self.forwarded,
            "sessions": self.sessions,
            "last_error": self.last_error,
        }

    async def flush(self, timeout_s: float) -> bool:
        """Before a clean stop: give an online node up to ``timeout_s`` to forward what the journal
        holds (the last bag of a run goes out before the NDEATH); False if some is left (it goes at
        the next start)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while self.node.phase is Phase.ONLINE and (self._dirty or self._counts or self.backlog):
            if loop.time() >= deadline:
                return False
            await asyncio.sleep(0.02)
        return self.backlog == 0

    # -- the session loop ---------------------------------------------------------------------------

    async def run(self) -> None:
        """Connect, serve, reconnect: forever, until cancelled; never raises anything else."""
        self.node.journal_id = self.store.journal_id
        self.node.set_counters(await self._guard(self.store.counters(), Counters()))
        self.backlog = await self._guard(self.store.unforwarded_count(), 0)
        delay = self.settings.reconnect_initial_s
        while True:
            ended_on_purpose = False
            try:
                await self._session()
            except _EndSession as exc:
                ended_on_purpose = True
                log.info("sparkplug_session_ended", why=str(exc))
            except (MqttError, OSError, EdgeError) as exc:
                self._lost(exc)
            except Exception as exc:  # a bug must not take the station down with it
                self._lost(exc)
                log.exception("sparkplug_session_failed")
            finally:
                self._client = None
                self.node.disconnected()
            if ended_on_purpose:
                delay = self.settings.reconnect_initial_s
                await asyncio.sleep(0.05)
                continue
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.settings.reconnect_max_s)

    async def _guard(self, coro: Any, default: Any) -> Any:
        try:
            return await coro
        except EdgeError as exc:
            log.error("sparkplug_journal_unreadable", error=str(exc))
            return default

    def _lost(self, exc: BaseException) -> None:
        self.last_error = f"{type(exc).__name__}: {exc}"
        was = self.node.phase
        self._repeats.log(
            log,
            "warning",
            "sparkplug_disconnected",
            broker=self.settings.broker.url,
            error=self.last_error,
            was=was.value,
            backlog=self.backlog,
        )

    async def _session(self) -> None:
        s = self.settings
        bd_seq = await self.store.next_bd_seq()
        will = self.node.will(bd_seq, wall_ms())
        client = open_client(
            s.broker,
            identifier=f"edge-{s.group_id}-{s.edge_node_id}",
            keepalive_s=s.keepalive_s,
            will=aiomqtt.Will(will.topic, will.payload, qos=1, retain=False),
            clean_session=True,
            max_inflight=max(20, s.max_inflight),
        )
        async with client:
            self._client = client
            self.sessions += 1
            for topic in self.node.subscriptions():
                await subscribe(client, topic, qos=1)
            failed = self._repeats.clear("sparkplug_disconnected")
            log.info(
                "sparkplug_connected", broker=s.broker.url, bd_seq=bd_seq, session=self.sessions,
                failed_attempts_not_logged=failed,
            )  # fmt: skip
            self.last_error = None
            self._inbox.clear()
            reader = asyncio.ensure_future(self._read(client))
            actor = asyncio.ensure_future(self._act(client))
            try:
                done, _ = await asyncio.wait({reader, actor}, return_when=asyncio.FIRST_COMPLETED)
                for task in done:
                    task.result()
            except asyncio.CancelledError:
                await self._say_goodbye(client)
                raise
            finally:
                for task in (reader, actor):
                    task.cancel()
                await asyncio.gather(reader, actor, return_exceptions=True)

    async def _say_goodbye(self, client: aiomqtt.Client) -> None:
        """A clean stop: the rig's DDEATH and the NDEATH (a clean DISCONNECT does not send the will)."""
        with contextlib.suppress(MqttError, asyncio.TimeoutError, OSError):
            for out in self.node.goodbye(wall_ms()):
                await publish(client, out.topic, out.payload, qos=1, timeout_s=1.0)
                log.info("sparkplug_death_sent", message=out.what, bd_seq=self.node.bd_seq)

    async def _read(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            payload = message.payload if isinstance(message.payload, bytes) else b""
            self._inbox.append((str(message.topic), payload))
            self._kick.set()

    # -- the actor: the only publisher ------------------------------------------------------------------

    async def _act(self, client: aiomqtt.Client) -> None:
        await self._inputs(client)  # the newest status and counters go into the birth
        await self._do(client, self.node.connected(wall_ms()))
        while True:
            self._kick.clear()
            await self._inputs(client)
            if self.node.phase is Phase.ONLINE and (self._dirty or self._resend_due):
                await self._forward(client)
                continue
            due = self.node.angle_due_ms
            if due is None:
                await self._kick.wait()
                continue
            # `asyncio.timeout`, not `wait_for`: Python 3.11's wait_for returns normally when the kick
            # and a cancellation arrive together, and the cancellation is lost; this task then waited
            # on the next kick for ever and the station's shutdown with it (1 demo in 6-8 hung).
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(max(0.0, (due - wall_ms()) / 1000)):
                    await self._kick.wait()
            if not self._kick.is_set() and self._status is not None:
                await self._do(client, self.node.status(self._status, wall_ms()))

    async def _do(self, client: aiomqtt.Client, actions: list[Action]) -> None:
        for action in actions:
            if isinstance(action, Disconnect):
                raise _EndSession(action.why)
            await publish(client, action.topic, action.payload, qos=1, retain=action.retain)
            if action.what == "NBIRTH":
                self._resend_due = self._dirty = True

    async def _inputs(self, client: aiomqtt.Client) -> None:
        now = wall_ms()
        counts, self._counts = self._counts, []
        for result_status in counts:
            await self._do(client, self.node.count(result_status, now))
        status = self._status
        if status is not None and status is not self._status_given:
            self._status_given = status
            await self._do(client, self.node.status(status, now))
        inbox, self._inbox = self._inbox, []
        for topic, payload in inbox:
            if is_state_topic(topic):
                await self._do(client, self.node.host_state(topic, payload, now))
            else:
                await self._do(client, self.node.command(topic, payload, now))

    async def _forward(self, client: aiomqtt.Client) -> None:
        """One window of store-and-forward: the re-sends due at a birth, else the oldest unforwarded."""
        born = self.node.born_at_ms or 0
        if self._resend_due:
            self._resend_due = False
            reports = (
                await self.store.last_forwarded(self.settings.resend_last)
                if self.settings.resend_last
                else []
            )
            if reports:
                await self._publish_bags(client, reports, born, resend=True)
            return
        reports = await self.store.unforwarded(self.settings.max_inflight)
        if not reports:
            self._dirty = False
            self.backlog = await self.store.unforwarded_count()
            return
        await self._publish_bags(client, reports, born, resend=False)

    async def _publish_bags(
        self, client: aiomqtt.Client, reports: list[BagReport], born_ms: int, *, resend: bool
    ) -> None:
        now = wall_ms()
        # Encoded and handed to paho in order, in this one step: the wire order is the seq order.
        tasks = []
        for rep in reports:
            historical = resend or int(rep.finished_at.timestamp() * 1000) < born_ms
            out = self.node.bag(rep, now, historical=historical)
            tasks.append(asyncio.ensure_future(publish(client, out.topic, out.payload, qos=1)))
        results = await asyncio.gather(*tasks, return_exceptions=True)
        acked = [rep.sequence for rep, res in zip(reports, results, strict=True) if res is None]
        if resend:
            self.resent += len(acked)
        elif acked:
            await self.store.mark_forwarded(acked)
            self.forwarded += len(acked)
            self.backlog = max(0, self.backlog - len(acked))
            if len(acked) > 1 or self.forwarded % 100 == 1:
                log.info("sparkplug_forwarded", count=len(acked), last=acked[-1], backlog=self.backlog)
        for res in results:
            if isinstance(res, BaseException):
                raise res


__all__ = ["ResultStore", "SparkplugEdgeNode", "wall_ms"]
