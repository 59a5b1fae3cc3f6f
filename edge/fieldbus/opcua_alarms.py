"""Latched faults as OPC UA alarms (AlarmConditionType events, Part 9) on the station object.

`AlarmBook` is the pure part: fault codes in (the controller's latched fault, one at a time, as
`StationStatus.fault_code` carries it), the conditions whose state changed out; an acknowledgement
is checked against the condition's last EventId.  `FaultAlarms` is the asyncua shell: one condition
per fault code (``Alarms.<Name>`` in the station's own namespace), its events emitted by the
station object (an event notifier), the Acknowledge method of AcknowledgeableConditionType bound
for them, and ConditionRefresh replaying those retained.  The condition objects carry no state
variables of their own (an instantiated AlarmConditionType is ~40 nodes each, 13 of them cost
memory the station does not have): a client reads a condition's state from its events.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from asyncua import Node, Server, ua
from asyncua.server.event_generator import EventGenerator

from edge.faults import FaultCode
from edge.fieldbus.opcua_build import nid, status
from edge.fieldbus.opcua_model import ALARM_CODES, alarm_key, camel
from edge.log import get_logger

log = get_logger("fieldbus.opcua")

ACKNOWLEDGE = nid(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge)


def severity(code: FaultCode) -> int:
    """OPC UA severity (1..1000): an open e-stop chain or a failed supervisor highest, axis faults
    above the other permissives (a person must look at the rig)."""
    if code in (FaultCode.ESTOP_CHAIN_OPEN, FaultCode.SUPERVISOR_FAILED):
        return 900
    return 800 if code >= 200 else 700


class AckRefused(Exception):
    """An Acknowledge the condition cannot take; ``status`` is the OPC UA status to answer."""

    def __init__(self, status: int, why: str) -> None:
        super().__init__(why)
        self.status = status


@dataclass
class Condition:
    """One fault's alarm: active while latched, unacknowledged until a person acknowledges it."""

    active: bool = False
    acked: bool = True
    message: str = ""
    event_id: bytes = b""

    @property
    def retain(self) -> bool:
        """Part 9: a condition is of interest (refreshed) while active or unacknowledged."""
        return self.active or not self.acked


class AlarmBook:
    """The alarm state of every fault code; no I/O."""

    def __init__(self) -> None:
        self.conditions: dict[FaultCode, Condition] = {c: Condition() for c in ALARM_CODES}
        self.latched = FaultCode.NONE

    def fault(self, code: int, text: str) -> list[FaultCode]:
        """The latched fault is now ``code`` (0: none): the conditions that changed, in order."""
        try:
            new = FaultCode(code)
        except ValueError:
            known = ", ".join(str(int(c)) for c in FaultCode)
            raise ValueError(f"fault code {code} is not a FaultCode (known: {known})") from None
        if new is self.latched:
            return []
        changed: list[FaultCode] = []
        if self.latched is not FaultCode.NONE:
            self.conditions[self.latched].active = False
            changed.append(self.latched)
        if new is not FaultCode.NONE:
            cond = self.conditions[new]
            cond.active, cond.acked, cond.message = True, False, text or new.text
            changed.append(new)
        self.latched = new
        return changed

    def acknowledge(self, code: FaultCode, event_id: bytes) -> None:
        cond = self.conditions[code]
        if event_id != cond.event_id:
            raise AckRefused(
                ua.StatusCodes.BadEventIdUnknown, "the EventId is not the condition's last event"
            )
        if cond.acked:
            raise AckRefused(
                ua.StatusCodes.BadConditionBranchAlreadyAcked, "the condition is already acknowledged"
            )
        cond.acked = True


#: Subtypes of built-in types asyncua's event fields cannot encode: UtcTime, Duration.
_SUBTYPES = {nid(294): ua.VariantType.DateTime, nid(290): ua.VariantType.Double}


def _builtin_types(data_types: dict[str, Any]) -> None:
    for name, dtype in data_types.items():
        if isinstance(dtype, ua.NodeId) and dtype in _SUBTYPES:
            data_types[name] = _SUBTYPES[dtype]


class FaultAlarms:
    """The asyncua side of the alarms; build with `create`."""

    def __init__(
        self, source: Node, source_name: str, conditions: dict[FaultCode, tuple[Node, EventGenerator]]
    ) -> None:
        self.book = AlarmBook()
        self._source = source
        self._source_name = source_name
        self._conditions = conditions
        self._by_node = {node.nodeid: code for code, (node, _) in conditions.items()}
        self._unknown = 0  # the unknown fault code last logged

    @classmethod
    async def create(cls, server: Server, source: Node, instance_ns: int) -> FaultAlarms:
        """The condition nodes under ``source`` (an event notifier from now) and their generators."""
        folder = await source.add_object(nid("Alarms", instance_ns), ua.QualifiedName("Alarms", instance_ns))
        name = (await source.read_display_name()).Text or ""
        conditions: dict[FaultCode, tuple[Node, EventGenerator]] = {}
        for i, code in enumerate(ALARM_CODES):
            key = alarm_key(code)
            node = await folder.add_object(
                nid(key, instance_ns), ua.QualifiedName(key.split(".")[-1], instance_ns)
            )
            gen = EventGenerator(server.iserver.isession)
            await gen.init(ua.ObjectIds.AlarmConditionType, source, add_generates_event=i == 0)
            _builtin_types(gen.event.data_types)
            conditions[code] = (node, gen)
        alarms = cls(source, name, conditions)
        server.iserver.isession.add_method_callback(ACKNOWLEDGE, alarms._acknowledge)
        return alarms

    async def show_fault(self, code: int, text: str) -> None:
        """Raise the alarm of a fault that latched, clear the one that cleared."""
        try:
            changed = self.book.fault(code, text)
        except ValueError as exc:
            if code != self._unknown:  # once, not at every status refresh
                log.warning("opcua_alarm_unknown_fault", fault_code=code, why=str(exc))
            self._unknown = code
            return
        self._unknown = 0
        for c in changed:
            await self._emit(c)
            log.info("opcua_alarm", fault_code=int(c), active=self.book.conditions[c].active)

    async def _emit(self, code: FaultCode, comment: str = "") -> None:
        cond = self.book.conditions[code]
        node, gen = self._conditions[code]
        ev = gen.event
        now = datetime.now(UTC)
        fields: dict[str, Any] = {
            "NodeId": node.nodeid,
            "SourceNode": self._source.nodeid,
            "SourceName": self._source_name,
            "ConditionName": camel(code.name.lower()),
            "ConditionClassId": nid(ua.ObjectIds.BaseConditionClassType),
            "BranchId": ua.NodeId(),
            "Severity": severity(code),
            "LastSeverity": severity(code),
            "Retain": cond.retain,
            "Quality": status(ua.StatusCodes.Good),
            "EnabledState": ua.LocalizedText("Enabled"),
            "EnabledState/Id": True,
            "ActiveState": ua.LocalizedText("Active" if cond.active else "Inactive"),
            "ActiveState/Id": cond.active,
            "ActiveState/TransitionTime": now,
            "AckedState": ua.LocalizedText("Acknowledged" if cond.acked else "Unacknowledged"),
            "AckedState/Id": cond.acked,
            "Comment": ua.LocalizedText(comment),
        }
        for name, value in fields.items():
            setattr(ev, name, value)
        message = f"fault {int(code)}: {cond.message or code.text}"
        await gen.trigger(time_attr=now, message=message if cond.active else f"cleared: {message}")
        cond.event_id = bytes(ev.EventId.Value)

    async def _acknowledge(self, parent: ua.NodeId, *args: ua.Variant) -> ua.StatusCode:
        code = self._by_node.get(parent)
        if code is None:
            return status(ua.StatusCodes.BadNodeIdUnknown)
        if len(args) != 2 or not isinstance(args[0].Value, bytes):
            return status(ua.StatusCodes.BadInvalidArgument)
        comment = args[1].Value.Text if isinstance(args[1].Value, ua.LocalizedText) else ""
        try:
            self.book.acknowledge(code, args[0].Value)
        except AckRefused as exc:
            log.warning("opcua_alarm_ack_refused", fault_code=int(code), why=str(exc))
            return status(exc.status)
        log.info("opcua_alarm_acknowledged", fault_code=int(code), comment=comment or "")
        await self._emit(code, comment or "")
        return status(ua.StatusCodes.Good)
