"""Sparkplug B 3.0 topics and the primary host's STATE message.

* ``spBv1.0/<group>/<type>/<edge node>[/<device>]`` with type NBIRTH, NDEATH, NDATA, NCMD, DBIRTH,
  DDEATH, DDATA, DCMD (spec 4.1);
* ``spBv1.0/STATE/<host id>``: retained, QoS 1, JSON ``{"online": bool, "timestamp": ms}`` (spec
  4.1.3; Sparkplug 2's ``STATE/<host>`` with a bare ONLINE/OFFLINE string is not used).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from enum import StrEnum

from edge.errors import EdgeError

NAMESPACE = "spBv1.0"


class TopicError(EdgeError, ValueError):
    """A topic or STATE message that is not Sparkplug B 3.0."""


class MessageType(StrEnum):
    NBIRTH = "NBIRTH"
    NDEATH = "NDEATH"
    NDATA = "NDATA"
    NCMD = "NCMD"
    DBIRTH = "DBIRTH"
    DDEATH = "DDEATH"
    DDATA = "DDATA"
    DCMD = "DCMD"

    @property
    def is_device(self) -> bool:
        return self.value.startswith("D")


@dataclass(frozen=True)
class Topic:
    group_id: str
    message_type: MessageType
    edge_node_id: str
    device_id: str | None = None

    def __str__(self) -> str:
        parts = [NAMESPACE, self.group_id, self.message_type.value, self.edge_node_id]
        if self.device_id is not None:
            parts.append(self.device_id)
        return "/".join(parts)

    @classmethod
    def parse(cls, topic: str) -> Topic:
        parts = topic.split("/")
        if len(parts) not in (4, 5) or parts[0] != NAMESPACE:
            raise TopicError(f"topic {topic!r} is not spBv1.0/<group>/<type>/<node>[/<device>]")
        try:
            mtype = MessageType(parts[2])
        except ValueError:
            raise TopicError(f"topic {topic!r}: unknown message type {parts[2]!r}") from None
        device = parts[4] if len(parts) == 5 else None
        if mtype.is_device != (device is not None):
            need = "needs" if mtype.is_device else "has no"
            raise TopicError(f"topic {topic!r}: {mtype.value} {need} a device")
        if not all(parts[1:]):
            raise TopicError(f"topic {topic!r} has an empty level")
        return cls(parts[1], mtype, parts[3], device)


def node_topic(group: str, mtype: MessageType, node: str, device: str | None = None) -> str:
    return str(Topic(group, mtype, node, device))


def state_topic(host_id: str) -> str:
    return f"{NAMESPACE}/STATE/{host_id}"


def is_state_topic(topic: str) -> bool:
    return topic.startswith(f"{NAMESPACE}/STATE/") and topic.count("/") == 2


@dataclass(frozen=True)
class HostState:
    """A primary host's STATE: online or not, as of its (connect) timestamp."""

    online: bool
    timestamp_ms: int

    def encode(self) -> bytes:
        return json.dumps({"online": self.online, "timestamp": self.timestamp_ms}).encode()

    @classmethod
    def decode(cls, data: bytes) -> HostState:
        try:
            obj = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise TopicError(f"STATE payload is not JSON: {exc}") from None
        if not isinstance(obj, dict):
            raise TopicError("STATE payload is not a JSON object")
        online, ts = obj.get("online"), obj.get("timestamp")
        if not isinstance(online, bool) or not isinstance(ts, int) or isinstance(ts, bool) or ts < 0:
            raise TopicError(f"STATE payload {obj!r} needs a boolean 'online' and an integer 'timestamp'")
        return cls(online, ts)


__all__ = [
    "NAMESPACE",
    "HostState",
    "MessageType",
    "Topic",
    "TopicError",
    "is_state_topic",
    "node_topic",
    "state_topic",
]
