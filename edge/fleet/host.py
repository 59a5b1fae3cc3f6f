"""The primary host's view of the fleet: a pure state machine, Sparkplug messages in, actions out.

`FleetHost.handle` takes one MQTT message (topic, payload bytes, the time it was received) and
returns what the shell (`edge.fleet.watch`) must do: `RecordBag` (write a bag to the fleet record),
`RequestRebirth` (publish NCMD ``Node Control/Rebirth``) and `Log` (one log line).  It does no I/O
and never raises on what a node sends: a bad topic, bytes that are not a payload or an alias no
birth declared are logged and counted.  This module holds the machine, its actions and the live
table's rows (`NodeRow`); a bag's data and its reading from metrics are `edge.fleet.bags`
(`FleetBag`, which `RecordBag` carries, is re-exported here).

Rules (Sparkplug B 3.0, each one a test in tests/fleet/test_host.py):

* A node is online from its NBIRTH until the NDEATH whose ``bdSeq`` is that birth's; an NDEATH with
  another ``bdSeq`` (the will of an older MQTT session, delivered late) is ignored.
* The NBIRTH's aliases name the node's metrics, the DBIRTH's its device's; data messages carry
  aliases only.  ``seq`` counts 0..255 and wraps, shared by the node and its device messages, and
  restarts at every birth.  A gap or an out-of-order ``seq`` is logged and a rebirth requested; the
  message itself is still used (a bag names itself, so keeping it is safe).
* Data from a node whose birth the host has not seen (or after its death), and an alias its birth
  did not declare, ask for a rebirth: the host cannot read the message without one.  A bag in such
  a message is still recorded, read with the station's published aliases
  (`edge.fleet.bags.PUBLISHED_ALIASES`): a host that restarts gets the bags its persistent session
  queued before any birth comes again.
* A bag is an NDATA holding ``Bag/Sequence``; it is keyed by (group, node, journal, sequence), and
  every copy of it is passed on as `RecordBag` (the record keeps the first).  The per-node counts
  (bags, historical, bag rate) count a bag once, however often it comes; historical values never
  overwrite the station's current ones.
* STATE messages (other hosts', our own) and commands (NCMD/DCMD) are not data: ignored.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

from edge.fleet import metrics as m
from edge.fleet.bags import PUBLISHED_ALIASES, BadBag, FleetBag, bag_from_metrics
from edge.fleet.payload import Metric, Payload, PayloadError, Value, decode
from edge.fleet.topics import MessageType, Topic, TopicError, is_state_topic

LogLevel = Literal["debug", "info", "warning", "error"]
NodeKey = tuple[str, str]  # (group_id, edge_node_id)

SEQ_MODULUS = 256
#: Bags per node remembered (by key) so a copy is not counted twice; a record keeps them all.
RECENT_BAGS = 4096
#: The window the bag rate is counted over.
RATE_WINDOW_MS = 60_000


# -- what comes out ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecordBag:
    bag: FleetBag


@dataclass(frozen=True)
class RequestRebirth:
    """Ask the node for a new birth (NCMD ``Node Control/Rebirth`` = true)."""

    group_id: str
    edge_node_id: str
    why: str


@dataclass(frozen=True)
class Log:
    event: str
    fields: Mapping[str, object]
    level: LogLevel = "info"


Action = RecordBag | RequestRebirth | Log


@dataclass(frozen=True)
class NodeRow:
    """One node in the live table (`FleetHost.snapshot`)."""

    group_id: str
    edge_node_id: str
    online: bool
    bd_seq: int | None
    journal: str | None
    software: str | None
    state: str | None  # PackML state name
    mode: str | None  # unit mode name
    fault_code: int | None
    fault_text: str | None
    ready: bool | None
    bags_ok: int | None  # the station's own counters (its journal's)
    bags_rejected: int | None
    bags_failed: int | None
    rig: Mapping[str, Value]  # device metric name -> value
    rig_online: bool
    last_bag: FleetBag | None
    bags: int  # distinct bags this host received (this run)
    bags_per_min: float  # live bags over the last `RATE_WINDOW_MS`
    historical: int  # distinct bags that came from store-and-forward
    duplicates: int  # copies of bags already seen (this run)
    gaps: int  # seq gaps and out-of-order messages
    faults: int  # times a fault latched
    births: int
    errors: int  # messages from this node that could not be read
    last_message_ms: int | None

    def as_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            k: getattr(self, k) for k in self.__dataclass_fields__ if k not in ("last_bag", "rig")
        }
        out["rig"] = dict(self.rig)
        out["last_bag"] = None if self.last_bag is None else self.last_bag.as_json()
        return out


# -- per-node state ---------------------------------------------------------------------------------


@dataclass
class _Device:
    online: bool = False
    aliases: dict[int, str] = field(default_factory=dict)
    values: dict[str, Value] = field(default_factory=dict)


@dataclass
class _Node:
    group_id: str
    edge_node_id: str
    online: bool = False
    bd_seq: int | None = None
    aliases: dict[int, str] = field(default_factory=dict)
    devices: dict[str, _Device] = field(default_factory=dict)
    expected_seq: int | None = None
    values: dict[str, Value] = field(default_factory=dict)  # station metrics by name
    last_bag: FleetBag | None = None
    recent: OrderedDict[tuple[str, str, str, int], None] = field(default_factory=OrderedDict)
    live_bag_ms: deque[int] = field(default_factory=deque)
    bags: int = 0
    historical: int = 0
    duplicates: int = 0
    gaps: int = 0
    faults: int = 0
    births: int = 0
    errors: int = 0
    unborn_reported: bool = False  # "data before birth" logged once until the next birth
    last_message_ms: int | None = None

    @property
    def key(self) -> NodeKey:
        return (self.group_id, self.edge_node_id)

    def ids(self) -> dict[str, object]:
        return {"group_id": self.group_id, "edge_node_id": self.edge_node_id}


#: Node metrics the host keeps as the station's current values.
_STATION_NAMES = frozenset(d.name for d in (*m.STATUS_METRICS, *m.COUNTER_METRICS, m.STATE, m.MODE))


# -- the machine ------------------------------------------------------------------------------------


class FleetHost:
    """Every node's state as the primary host sees it; feed it messages with `handle`."""

    def __init__(self, *, rate_window_ms: int = RATE_WINDOW_MS, recent_bags: int = RECENT_BAGS) -> None:
        self._nodes: dict[NodeKey, _Node] = {}
        self._rate_window_ms = rate_window_ms
        self._recent_bags = recent_bags
        self.messages = 0
        self.errors = 0  # messages that could not be read (bad topic, payload, alias, bag)
        self.ignored = 0  # STATE and command messages
        self.bags = 0  # bag messages, copies included
        self.last_message_ms: int | None = None

    def __repr__(self) -> str:
        online = sum(n.online for n in self._nodes.values())
        return f"<FleetHost nodes={len(self._nodes)} online={online} messages={self.messages}>"

    # -- input ------------------------------------------------------------------------------------

    def handle(self, topic: str, payload: bytes, received_ms: int) -> list[Action]:
        """The actions one message calls for; never raises on what a node sent."""
        self.messages += 1
        self.last_message_ms = received_ms
        if is_state_topic(topic):
            self.ignored += 1
            return []
        try:
            t = Topic.parse(topic)
        except TopicError as exc:
            self.errors += 1
            return [Log("fleet_bad_topic", {"topic": topic, "error": str(exc)}, "warning")]
        if t.message_type in (MessageType.NCMD, MessageType.DCMD):
            self.ignored += 1
            return []
        node = self._node(t)
        node.last_message_ms = received_ms
        try:
            p = decode(payload)
        except PayloadError as exc:
            return self._error(node, "fleet_bad_payload", topic=topic, error=str(exc))
        handler = {
            MessageType.NBIRTH: self._nbirth,
            MessageType.NDEATH: self._ndeath,
            MessageType.NDATA: self._data,
            MessageType.DBIRTH: self._dbirth,
            MessageType.DDEATH: self._ddeath,
            MessageType.DDATA: self._data,
        }[t.message_type]
        return handler(node, t, p, received_ms)

    def _node(self, t: Topic) -> _Node:
        key = (t.group_id, t.edge_node_id)
        node = self._nodes.get(key)
        if node is None:
            node = self._nodes[key] = _Node(t.group_id, t.edge_node_id)
        return node

    def _error(self, node: _Node, event: str, **fields: object) -> list[Action]:
        self.errors += 1
        node.errors += 1
        return [Log(event, {**node.ids(), **fields}, "warning")]

    # -- births and deaths ------------------------------------------------------------------------

    def _nbirth(self, node: _Node, t: Topic, p: Payload, received_ms: int) -> list[Action]:
        named = {x.name: x for x in p.metrics if x.name is not None}
        bd = named.get(m.BD_SEQ.name)
        bd_seq = bd.value if bd is not None else None
        if not isinstance(bd_seq, int) or isinstance(bd_seq, bool) or p.seq is None:
            what = "no seq" if p.seq is None else f"bdSeq is {bd_seq!r}"
            return self._error(node, "fleet_bad_birth", topic=str(t), error=f"NBIRTH without a usable {what}")
        rebirth = node.online and node.bd_seq == bd_seq
        node.online = True
        node.bd_seq = bd_seq
        node.aliases = {x.alias: x.name for x in p.metrics if x.name is not None and x.alias is not None}
        node.devices = {}  # every device births again after its node
        node.expected_seq = (p.seq + 1) % SEQ_MODULUS
        node.births += 1
        node.unborn_reported = False
        node.values = {}
        actions = self._station_values(node, named)
        journal, software = named.get(m.JOURNAL.name), named.get(m.SOFTWARE.name)
        node.values[m.JOURNAL.name] = journal.value if journal is not None else None
        node.values[m.SOFTWARE.name] = software.value if software is not None else None
        fields = {**node.ids(), "bd_seq": bd_seq, "journal": node.values[m.JOURNAL.name], "rebirth": rebirth}
        return [Log("fleet_node_birth", {**fields, "software": node.values[m.SOFTWARE.name]}), *actions]

    def _ndeath(self, node: _Node, t: Topic, p: Payload, received_ms: int) -> list[Action]:
        named = m.resolve(p.metrics, node.aliases)  # the will is named; a clean NDEATH may use the alias
        bd_metric = named.get(m.BD_SEQ.name)
        bd_seq = bd_metric.value if bd_metric is not None else None
        if not isinstance(bd_seq, int) or isinstance(bd_seq, bool):
            return self._error(node, "fleet_bad_death", topic=str(t), error=f"NDEATH bdSeq is {bd_seq!r}")
        if not node.online or node.bd_seq != bd_seq:
            return [Log("fleet_stale_death", {**node.ids(), "bd_seq": bd_seq, "current_bd_seq": node.bd_seq})]
        node.online = False
        node.expected_seq = None
        for device in node.devices.values():
            device.online = False
        return [Log("fleet_node_death", {**node.ids(), "bd_seq": bd_seq}, "warning")]

    def _dbirth(self, node: _Node, t: Topic, p: Payload, received_ms: int) -> list[Action]:
        if not node.online:
            return self._unborn(node, t)
        actions = self._check_seq(node, t, p)
        assert t.device_id is not None  # a device message has a device (Topic.parse)
        device = node.devices[t.device_id] = _Device(online=True)
        device.aliases = {x.alias: x.name for x in p.metrics if x.name is not None and x.alias is not None}
        device.values = {x.name: x.value for x in p.metrics if x.name is not None and not x.is_historical}
        return [*actions, Log("fleet_device_birth", {**node.ids(), "device_id": t.device_id})]

    def _ddeath(self, node: _Node, t: Topic, p: Payload, received_ms: int) -> list[Action]:
        if not node.online:
            return self._unborn(node, t)
        actions = self._check_seq(node, t, p)
        assert t.device_id is not None
        device = node.devices.get(t.device_id)
        if device is not None:
            device.online = False
        return [*actions, Log("fleet_device_death", {**node.ids(), "device_id": t.device_id}, "warning")]

    def _unborn(self, node: _Node, t: Topic) -> list[Action]:
        """A message the host cannot read without the node's (or device's) birth: ask for one.  The
        log line comes once until the next birth; the request every time (the shell limits its rate)."""
        if not node.online:
            why = "after its death" if node.births else "before its birth"
        else:
            why = f"before the birth of device {t.device_id}"
        actions: list[Action] = []
        if not node.unborn_reported:
            node.unborn_reported = True
            fields = {**node.ids(), "topic": str(t), "message_type": t.message_type.value, "why": why}
            actions.append(Log("fleet_data_before_birth", fields, "warning"))
        return [*actions, RequestRebirth(node.group_id, node.edge_node_id, f"{t.message_type.value} {why}")]

    def _check_seq(self, node: _Node, t: Topic, p: Payload) -> list[Action]:
        expected = node.expected_seq
        if p.seq is None:
            node.gaps += 1
            fields = {**node.ids(), "topic": str(t), "expected": expected}
            return [
                Log("fleet_seq_missing", fields, "warning"),
                RequestRebirth(node.group_id, node.edge_node_id, f"{t.message_type.value} without a seq"),
            ]
        node.expected_seq = (p.seq + 1) % SEQ_MODULUS
        if expected is None or p.seq == expected:
            return []
        node.gaps += 1
        fields = {**node.ids(), "topic": str(t), "expected": expected, "seq": p.seq}
        return [
            Log("fleet_seq_gap", fields, "warning"),
            RequestRebirth(node.group_id, node.edge_node_id, f"seq {p.seq} where {expected} was due"),
        ]

    # -- data -------------------------------------------------------------------------------------

    def _data(self, node: _Node, t: Topic, p: Payload, received_ms: int) -> list[Action]:
        device = None if t.device_id is None else node.devices.get(t.device_id)
        if not node.online or (t.device_id is not None and (device is None or not device.online)):
            actions = self._unborn(node, t)
            if t.device_id is None:
                # A bag names itself: read it by the published aliases rather than lose it.
                named = m.resolve(p.metrics, PUBLISHED_ALIASES)
                seq_metric = named.get(m.BAG_SEQUENCE.name)
                if seq_metric is not None and seq_metric.value is not None:
                    actions += self._bag(node, t, p, named, received_ms)
            return actions
        actions = self._check_seq(node, t, p)
        aliases = node.aliases if device is None else device.aliases
        unknown = sorted({x.alias for x in p.metrics if x.name is None and x.alias not in aliases}, key=str)
        if unknown:
            actions += self._error(node, "fleet_unknown_alias", topic=str(t), aliases=unknown)
            actions.append(RequestRebirth(node.group_id, node.edge_node_id, f"unknown alias {unknown[0]}"))
        named = m.resolve(p.metrics, aliases)
        if device is not None:
            device.values.update({k: x.value for k, x in named.items() if not x.is_historical})
            return actions
        actions += self._station_values(node, named)
        seq_metric = named.get(m.BAG_SEQUENCE.name)
        if seq_metric is not None and seq_metric.value is not None:
            actions += self._bag(node, t, p, named, received_ms)
        return actions

    def _station_values(self, node: _Node, named: Mapping[str, Metric]) -> list[Action]:
        """Take the station's current values (never a historical one); log state and fault edges."""
        actions: list[Action] = []
        before = dict(node.values)
        for name, x in named.items():
            if name in _STATION_NAMES and not x.is_historical:
                node.values[name] = x.value
        code_was, code = before.get(m.FAULT_CODE.name), node.values.get(m.FAULT_CODE.name)
        if code != code_was and isinstance(code, int) and code != 0:
            node.faults += 1
            text = node.values.get(m.FAULT_TEXT.name)
            actions.append(Log("fleet_node_fault", {**node.ids(), "code": code, "text": text}, "warning"))
        elif code_was not in (None, 0) and code == 0:
            actions.append(Log("fleet_node_fault_cleared", {**node.ids(), "code": code_was}))
        state = node.values.get(m.STATE_NAME.name)
        if m.STATE_NAME.name in before and state != before[m.STATE_NAME.name]:
            was = before[m.STATE_NAME.name]
            actions.append(Log("fleet_node_state", {**node.ids(), "state": state, "was": was}))
        return actions

    def _bag(
        self, node: _Node, t: Topic, p: Payload, named: Mapping[str, Metric], received_ms: int
    ) -> list[Action]:
        try:
            bag = bag_from_metrics(
                named,
                group_id=node.group_id,
                edge_node_id=node.edge_node_id,
                birth_journal=node.values.get(m.JOURNAL.name),
                bd_seq=node.bd_seq,
                payload_timestamp_ms=p.timestamp_ms,
                received_ms=received_ms,
            )
        except BadBag as exc:
            return self._error(node, "fleet_bad_bag", topic=str(t), error=str(exc))
        self.bags += 1
        if bag.key in node.recent:
            node.duplicates += 1
            node.recent.move_to_end(bag.key)
        else:
            node.recent[bag.key] = None
            if len(node.recent) > self._recent_bags:
                node.recent.popitem(last=False)
            node.bags += 1
            if bag.historical:
                node.historical += 1
            else:
                node.live_bag_ms.append(received_ms)
        last = node.last_bag
        if last is None or (bag.finished_at_ms, bag.sequence) >= (last.finished_at_ms, last.sequence):
            node.last_bag = bag
        return [RecordBag(bag)]

    # -- output -----------------------------------------------------------------------------------

    def snapshot(self, now_ms: int | None = None) -> list[NodeRow]:
        """Every node seen, by group and node id; the bag rate as of ``now_ms`` (default: the last
        message's time)."""
        now = now_ms if now_ms is not None else (self.last_message_ms or 0)
        return [self._row(self._nodes[k], now) for k in sorted(self._nodes)]

    def node(self, group_id: str, edge_node_id: str, now_ms: int | None = None) -> NodeRow | None:
        node = self._nodes.get((group_id, edge_node_id))
        if node is None:
            return None
        return self._row(node, now_ms if now_ms is not None else (self.last_message_ms or 0))

    def _row(self, node: _Node, now_ms: int) -> NodeRow:
        while node.live_bag_ms and node.live_bag_ms[0] <= now_ms - self._rate_window_ms:
            node.live_bag_ms.popleft()
        v = node.values

        def num(name: str) -> int | None:
            x = v.get(name)
            return x if isinstance(x, int) and not isinstance(x, bool) else None

        def text(name: str) -> str | None:
            x = v.get(name)
            return x if isinstance(x, str) else None

        ready = v.get(m.READY.name)
        rig = next(iter(node.devices.values()), None)
        return NodeRow(
            group_id=node.group_id,
            edge_node_id=node.edge_node_id,
            online=node.online,
            bd_seq=node.bd_seq,
            journal=text(m.JOURNAL.name),
            software=text(m.SOFTWARE.name),
            state=text(m.STATE_NAME.name),
            mode=text(m.MODE_NAME.name),
            fault_code=num(m.FAULT_CODE.name),
            fault_text=text(m.FAULT_TEXT.name),
            ready=ready if isinstance(ready, bool) else None,
            bags_ok=num(m.BAGS_OK.name),
            bags_rejected=num(m.BAGS_REJECTED.name),
            bags_failed=num(m.BAGS_FAILED.name),
            rig=dict(rig.values) if rig is not None else {},
            rig_online=rig is not None and rig.online,
            last_bag=node.last_bag,
            bags=node.bags,
            bags_per_min=len(node.live_bag_ms) * 60_000 / self._rate_window_ms,
            historical=node.historical,
            duplicates=node.duplicates,
            gaps=node.gaps,
            faults=node.faults,
            births=node.births,
            errors=node.errors,
            last_message_ms=node.last_message_ms,
        )


__all__ = [
    "Action",
    "FleetBag",
    "FleetHost",
    "Log",
    "NodeKey",
    "NodeRow",
    "RecordBag",
    "RequestRebirth",
]
