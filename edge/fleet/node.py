"""The station as a Sparkplug B 3.0 edge node: a pure machine, no sockets and no clock.

`EdgeNode` is told what happens (a session is about to connect, it connected, the primary host's
STATE, a command, the station's status, a bag to send) and answers with the messages to publish
(`Out`), each already encoded with its ``seq``; its shell (`edge.fleet.edge_node`) only moves them
over MQTT, in the order given.  The rules it keeps (spec 3.0 section in brackets):

* Every MQTT session has its own ``bdSeq`` (the shell takes it from the journal, so a restart never
  reuses one): the NDEATH registered as the will carries it, and so does the NBIRTH [6.4.20].
* With a primary host configured, nothing is born until that host's STATE says online with a
  timestamp no older than the last one seen; an offline STATE (or the host's will) ends the
  session: NDEATH, disconnect, and connect again to wait for it [5.x, "primary host application"].
* NBIRTH has seq 0 and names every metric with its alias, type and unit; DBIRTH (the rig) follows;
  every later message takes the next seq, 0..255 wrapping [6.4.19].
* ``Node Control/Rebirth`` = true in an NCMD is a new NBIRTH + DBIRTH on the same session and
  bdSeq; any other command (NCMD metric, or any DCMD) is refused and logged [6.4.21].
* Status is reported by exception (only what changed); a bag is one NDATA.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from edge.fieldbus.base import StationStatus
from edge.fleet import metrics as mx
from edge.fleet.config import SparkplugSettings
from edge.fleet.payload import DataType, Metric, Payload, PayloadError, Value, decode, encode
from edge.fleet.topics import HostState, MessageType, Topic, TopicError, node_topic, state_topic
from edge.log import get_logger
from edge.results import ResultStatus

log = get_logger("fleet.node")

#: The rig's angle alone is sent again once it moved this far, at most once per `ANGLE_PERIOD_MS`
#: (the status loop sees every step of a move; a historian needs the rest positions, not each step).
ANGLE_DEADBAND_DEG = 1.0
ANGLE_PERIOD_MS = 1000


class Phase(StrEnum):
    """Where the node's link is: what `edge status` and OPC UA show."""

    DISABLED = "disabled"  # [sparkplug] enabled = false (the shell's state; the machine is never in it)
    OFFLINE = "offline"  # no MQTT session
    WAITING_HOST = "waiting_host"  # connected; the primary host is not online: results stay journalled
    ONLINE = "online"  # born: results and status are published


@dataclass(frozen=True)
class Out:
    """One MQTT message to publish (QoS 1)."""

    topic: str
    payload: bytes
    retain: bool = False
    what: str = ""


@dataclass(frozen=True)
class Disconnect:
    """End the session now (after publishing what came before it)."""

    why: str


Action = Out | Disconnect


class EdgeNode:
    """The edge node's Sparkplug state (see the module docstring)."""

    def __init__(self, settings: SparkplugSettings, journal_id: str) -> None:
        self.settings = settings
        self.journal_id = journal_id
        self.phase = Phase.OFFLINE
        self.bd_seq = -1
        self._seq = 0
        self._host_ts = -1  # the newest primary-host STATE timestamp seen
        self.host_online: bool | None = None  # None: no STATE seen (or no primary host)
        self._status = StationStatus()
        self._counters = mx.Counters()
        self._sent_status: dict[mx.MetricDef, Value] | None = None
        self._sent_counters: dict[mx.MetricDef, Value] | None = None
        self._sent_rig: dict[mx.MetricDef, Value] | None = None
        self._sent_angle = 0.0
        self._angle_sent_ms = 0
        self.angle_due_ms: int | None = None  # when a held-back angle is due (call `status` again then)
        self.born_at_ms: int | None = None
        self.births = 0
        self.refused_commands = 0

    def __repr__(self) -> str:
        s = self.settings
        return f"<EdgeNode {s.group_id}/{s.edge_node_id} {self.phase.value} bdSeq={self.bd_seq}>"

    # -- topics -----------------------------------------------------------------------------------

    def _topic(self, mtype: MessageType) -> str:
        s = self.settings
        device = s.device_id if mtype.is_device else None
        return node_topic(s.group_id, mtype, s.edge_node_id, device)

    def subscriptions(self) -> list[str]:
        """What the session subscribes to: its own commands, and the primary host's STATE."""
        subs = [self._topic(MessageType.NCMD), self._topic(MessageType.DCMD)]
        if self.settings.primary_host_id is not None:
            subs.append(state_topic(self.settings.primary_host_id))
        return subs

    # -- session ----------------------------------------------------------------------------------

    def will(self, bd_seq: int, now_ms: int) -> Out:
        """The NDEATH to register as the will of the session about to connect with ``bd_seq``."""
        if not 0 <= bd_seq <= 255:
            raise ValueError(f"bdSeq {bd_seq} is not 0..255")
        self.bd_seq = bd_seq
        return Out(self._topic(MessageType.NDEATH), self._death(now_ms), what="NDEATH")

    def _death(self, now_ms: int) -> bytes:
        return encode(Payload(now_ms, [mx.BD_SEQ.metric(self.bd_seq, birth=True)]))

    def connected(self, now_ms: int) -> list[Action]:
        """The session is up (subscriptions made): born now, or once the primary host is online."""
        self.phase = Phase.WAITING_HOST
        if self.settings.primary_host_id is None:
            return self._birth(now_ms)
        if self.host_online:
            return self._birth(now_ms)
        return []

    def disconnected(self) -> None:
        self.phase = Phase.OFFLINE
        self.born_at_ms = None

    def death(self, now_ms: int) -> Out:
        """The NDEATH to publish before a clean disconnect (the will is not sent then)."""
        return Out(self._topic(MessageType.NDEATH), self._death(now_ms), what="NDEATH")

    def goodbye(self, now_ms: int) -> list[Out]:
        """A clean stop: the rig's DDEATH (it is being closed), then the NDEATH (a clean DISCONNECT
        does not send the will); nothing when the node is not born."""
        if self.phase is not Phase.ONLINE:
            return []
        ddeath = Out(
            self._topic(MessageType.DDEATH), encode(Payload(now_ms, [], self._next_seq())), what="DDEATH"
        )
        return [ddeath, self.death(now_ms)]

    def _next_seq(self) -> int:
        seq = self._seq
        self._seq = (self._seq + 1) % 256
        return seq

    def _birth(self, now_ms: int) -> list[Action]:
        self._seq = 0
        node = mx.birth_metrics(
            bd_seq=self.bd_seq,
            journal_id=self.journal_id,
            status=self._status,
            counters=self._counters,
            timestamp_ms=now_ms,
        )
        nbirth = Out(
            self._topic(MessageType.NBIRTH), encode(Payload(now_ms, node, self._next_seq())), what="NBIRTH"
        )
        rig = mx.device_birth_metrics(self._status, now_ms)
        dbirth = Out(
            self._topic(MessageType.DBIRTH), encode(Payload(now_ms, rig, self._next_seq())), what="DBIRTH"
        )
        self.phase = Phase.ONLINE
        self.born_at_ms = now_ms
        self.births += 1
        self._sent_status = mx.status_values(self._status)
        self._sent_counters = mx.counter_values(self._counters)
        self._sent_rig = mx.rig_values(self._status)
        self._sent_angle = self._status.rig_angle_deg
        log.info(
            "sparkplug_birth",
            group=self.settings.group_id,
            node=self.settings.edge_node_id,
            bd_seq=self.bd_seq,
            births=self.births,
        )
        return [nbirth, dbirth]

    # -- inputs -----------------------------------------------------------------------------------

    def host_state(self, topic: str, data: bytes, now_ms: int) -> list[Action]:
        """A STATE message on the primary host's topic."""
        host = self.settings.primary_host_id
        if host is None or topic != state_topic(host):
            return []
        try:
            state = HostState.decode(data)
        except TopicError as exc:
            log.warning("sparkplug_state_invalid", topic=topic, error=str(exc))
            return []
        if state.timestamp_ms < self._host_ts:
            log.info("sparkplug_state_stale", host=host, timestamp=state.timestamp_ms, newest=self._host_ts)
            return []
        self._host_ts = state.timestamp_ms
        was, self.host_online = self.host_online, state.online
        if state.online:
            if was is not True:
                log.info("sparkplug_host_online", host=host)
            return self._birth(now_ms) if self.phase is Phase.WAITING_HOST else []
        log.warning(
            "sparkplug_host_offline", host=host, action="results stay in the journal until it returns"
        )
        if self.phase is Phase.ONLINE:
            return [self.death(now_ms), Disconnect(f"primary host {host} is offline")]
        return []

    def command(self, topic: str, data: bytes, now_ms: int) -> list[Action]:
        """An NCMD or DCMD: ``Node Control/Rebirth`` = true is honoured; nothing else is accepted."""
        try:
            t = Topic.parse(topic)
            payload = decode(data)
        except (TopicError, PayloadError) as exc:
            self.refused_commands += 1
            log.warning("sparkplug_command_refused", topic=topic, why=str(exc))
            return []
        rebirth = False
        for m in payload.metrics:
            is_rebirth = m.name == mx.REBIRTH.name or (m.name is None and m.alias == mx.REBIRTH.alias)
            if t.message_type is MessageType.NCMD and is_rebirth and m.datatype is DataType.BOOLEAN:
                rebirth = rebirth or m.value is True
                continue
            self.refused_commands += 1
            log.warning(
                "sparkplug_command_refused",
                topic=topic,
                metric=m.name or f"alias {m.alias}",
                why="only Node Control/Rebirth is accepted over MQTT",
            )
        if not rebirth:
            return []
        if self.phase is not Phase.ONLINE:
            log.info("sparkplug_rebirth_deferred", why=f"the node is {self.phase.value}")
            return []
        log.info("sparkplug_rebirth_requested", topic=topic)
        return self._birth(now_ms)

    def set_counters(self, counters: mx.Counters) -> None:
        """The journal's counts (at start; `bag` keeps them after)."""
        self._counters = counters

    def status(self, status: StationStatus, now_ms: int) -> list[Action]:
        """The station's status changed: the metrics that differ, by exception."""
        self._status = status
        if self.phase is not Phase.ONLINE:
            return []
        out: list[Action] = []
        new = mx.status_values(status)
        node = mx.changed(new, self._sent_status, now_ms)
        if node:
            self._sent_status = new
            out.append(self._data(MessageType.NDATA, node, now_ms, "status"))
        rig = mx.rig_values(status)
        sent = self._sent_rig or {}
        moved = abs(status.rig_angle_deg - self._sent_angle) >= ANGLE_DEADBAND_DEG
        due = now_ms - self._angle_sent_ms >= ANGLE_PERIOD_MS
        significant = {d: v for d, v in rig.items() if d is not mx.RIG_ANGLE}
        self.angle_due_ms = self._angle_sent_ms + ANGLE_PERIOD_MS if moved and not due else None
        if (moved and due) or any(sent.get(d) != v for d, v in significant.items()):
            metrics = mx.changed(rig, self._sent_rig, now_ms)
            if metrics:
                self._sent_rig, self._sent_angle, self._angle_sent_ms = rig, status.rig_angle_deg, now_ms
                self.angle_due_ms = None
                out.append(self._data(MessageType.DDATA, metrics, now_ms, "rig"))
        return out

    def _data(self, mtype: MessageType, metrics: list[Metric], now_ms: int, what: str) -> Out:
        return Out(self._topic(mtype), encode(Payload(now_ms, metrics, self._next_seq())), what=what)

    def count(self, status: ResultStatus, now_ms: int) -> list[Action]:
        """A result became final in the journal: the counters, sent if online (else in the next birth)."""
        self._counters = self._counters.plus(status)
        if self.phase is not Phase.ONLINE:
            return []
        new = mx.counter_values(self._counters)
        metrics = mx.changed(new, self._sent_counters, now_ms)
        self._sent_counters = new
        return [self._data(MessageType.NDATA, metrics, now_ms, "counters")] if metrics else []

    def bag(self, report: mx.BagReport, now_ms: int, *, historical: bool) -> Out:
        """One bag's NDATA (only while online)."""
        if self.phase is not Phase.ONLINE:
            raise RuntimeError(f"sparkplug: bag {report.sequence} while the node is {self.phase.value}")
        metrics = mx.bag_metrics(report, historical=historical)
        return self._data(MessageType.NDATA, metrics, now_ms, f"bag {report.sequence}")


__all__ = ["ANGLE_DEADBAND_DEG", "ANGLE_PERIOD_MS", "Action", "Disconnect", "EdgeNode", "Out", "Phase"]
