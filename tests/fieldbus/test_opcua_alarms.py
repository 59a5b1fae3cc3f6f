"""Latched faults as OPC UA alarms: the pure book, then a real asyncua client subscribing,
receiving the alarm, acknowledging it and seeing it clear."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import pytest
from asyncua import Client, ua

from edge.faults import FaultCode
from edge.fieldbus.base import StationStatus
from edge.fieldbus.opcua_alarms import AckRefused, AlarmBook, severity
from edge.fieldbus.opcua_model import alarm_key
from edge.fieldbus.opcua_server import OpcUaServer
from tests.fieldbus.opcua_helpers import STATION, client, running_server, station

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]

ACK = ua.NodeId(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge)


@pytest.fixture(scope="module")
def anyio_backend() -> str:
    return "asyncio"


def test_a_fault_raises_its_condition_and_clearing_it_leaves_it_until_acknowledged() -> None:
    book = AlarmBook()
    assert book.fault(201, "stall on the rail") == [FaultCode.AXIS_STALL]
    stall = book.conditions[FaultCode.AXIS_STALL]
    assert (stall.active, stall.acked, stall.retain, stall.message) == (
        True,
        False,
        True,
        "stall on the rail",
    )
    assert book.fault(201, "stall on the rail") == [], "an unchanged fault changes nothing"
    assert book.fault(0, "") == [FaultCode.AXIS_STALL]
    assert (stall.active, stall.retain) == (False, True), "inactive, retained until acknowledged"
    stall.event_id = b"e1"
    with pytest.raises(AckRefused, match="not the condition's last event") as stale:
        book.acknowledge(FaultCode.AXIS_STALL, b"e0")
    assert stale.value.status == ua.StatusCodes.BadEventIdUnknown
    book.acknowledge(FaultCode.AXIS_STALL, b"e1")
    assert not stall.retain
    with pytest.raises(AckRefused, match="already acknowledged") as twice:
        book.acknowledge(FaultCode.AXIS_STALL, b"e1")
    assert twice.value.status == ua.StatusCodes.BadConditionBranchAlreadyAcked


def test_one_fault_replacing_another_clears_the_first() -> None:
    book = AlarmBook()
    book.fault(101, "")
    assert book.fault(203, "") == [FaultCode.ESTOP_CHAIN_OPEN, FaultCode.AXIS_LOST_HOME]
    assert book.conditions[FaultCode.ESTOP_CHAIN_OPEN].active is False
    assert book.conditions[FaultCode.AXIS_LOST_HOME].message == FaultCode.AXIS_LOST_HOME.text


def test_an_unknown_fault_code_is_refused_by_name() -> None:
    known = "0, 101, 102, 103, 104, 105, 106, 201, 202, 203, 204, 205, 206, 207, 301"
    with pytest.raises(ValueError) as err:
        AlarmBook().fault(150, "")
    assert str(err.value) == f"fault code 150 is not a FaultCode (known: {known})"


def test_severities() -> None:
    assert severity(FaultCode.ESTOP_CHAIN_OPEN) == 900
    assert severity(FaultCode.AXIS_STALL) == 800
    assert severity(FaultCode.GUARD_OPEN) == 700


class Events:
    def __init__(self) -> None:
        self.queue: asyncio.Queue[Any] = asyncio.Queue()

    def event_notification(self, event: Any) -> None:
        self.queue.put_nowait(event.get_event_props_as_fields_dict())

    async def next(self, condition: ua.NodeId) -> dict[str, ua.Variant]:
        while True:
            fields = await asyncio.wait_for(self.queue.get(), 5)
            if fields.get("NodeId") is not None and fields["NodeId"].Value == condition:
                return fields


@pytest.fixture
async def server(tmp_path_factory: pytest.TempPathFactory) -> AsyncIterator[OpcUaServer]:
    async with running_server(tmp_path_factory.mktemp("state")) as s:
        yield s


async def _subscribe(c: Client) -> tuple[Events, ua.NodeId, ua.Node]:
    _, root = await station(c)
    events = Events()
    sub = await c.create_subscription(10, events)
    await sub.subscribe_events(root, ua.ObjectIds.AlarmConditionType)
    return events, ua.NodeId(alarm_key(FaultCode.AXIS_STALL), 1), root


async def test_subscribe_receive_acknowledge_and_clear_an_alarm(server: OpcUaServer) -> None:
    async with client(server.endpoint_url, "op", "op-pw") as c:
        events, stall, root = await _subscribe(c)
        assert ua.EventNotifier.SubscribeToEvents in await root.read_event_notifier()
        await server.show_status(StationStatus(fault_code=201, fault_text="stall: rail stopped at 12.0 deg"))
        raised = await events.next(stall)
        assert raised["ActiveState/Id"].Value is True and raised["AckedState/Id"].Value is False
        assert raised["Severity"].Value == 800 and raised["Retain"].Value is True
        assert raised["Message"].Value.Text == "fault 201: stall: rail stopped at 12.0 deg"
        assert raised["SourceName"].Value == STATION and raised["ConditionName"].Value == "AxisStall"
        event_id = raised["EventId"].Value
        cond = c.get_node(stall)
        with pytest.raises(ua.uaerrors.BadEventIdUnknown):
            await cond.call_method(
                ACK, ua.Variant(b"stale", ua.VariantType.ByteString), ua.LocalizedText("x")
            )
        await cond.call_method(ACK, ua.Variant(event_id, ua.VariantType.ByteString), ua.LocalizedText("seen"))
        acked = await events.next(stall)
        assert acked["AckedState/Id"].Value is True and acked["ActiveState/Id"].Value is True
        assert acked["Comment"].Value.Text == "seen"
        with pytest.raises(ua.uaerrors.BadConditionBranchAlreadyAcked):
            await cond.call_method(ACK, acked["EventId"], ua.LocalizedText("again"))
        await server.show_status(StationStatus(fault_code=0))
        cleared = await events.next(stall)
        assert cleared["ActiveState/Id"].Value is False and cleared["Retain"].Value is False


async def test_viewers_may_not_acknowledge(server: OpcUaServer) -> None:
    await server.show_status(StationStatus(fault_code=102))
    async with client(server.endpoint_url, "viewer", "view-pw") as c:
        cond = c.get_node(ua.NodeId(alarm_key(FaultCode.GUARD_OPEN), 1))
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await cond.call_method(ACK, ua.Variant(b"x", ua.VariantType.ByteString), ua.LocalizedText(""))
    assert server._alarms is not None and not server._alarms.book.conditions[FaultCode.GUARD_OPEN].acked


async def test_condition_refresh_replays_the_active_alarm(server: OpcUaServer) -> None:
    await server.show_status(StationStatus(fault_code=101))
    async with client(server.endpoint_url, "op", "op-pw") as c:
        events = Events()
        _, root = await station(c)
        sub = await c.create_subscription(10, events)
        await sub.subscribe_events(root, ua.ObjectIds.AlarmConditionType)
        await c.nodes.server.call_method(
            ua.NodeId(ua.ObjectIds.ConditionType_ConditionRefresh),
            ua.Variant(sub.subscription_id, ua.VariantType.UInt32),
        )
        replayed = await events.next(ua.NodeId(alarm_key(FaultCode.ESTOP_CHAIN_OPEN), 1))
        assert replayed["ActiveState/Id"].Value is True and replayed["Severity"].Value == 900


async def test_an_unknown_fault_code_on_the_bus_is_logged_once(server: OpcUaServer) -> None:
    import structlog

    with structlog.testing.capture_logs() as logs:
        for _ in range(3):
            await server.show_status(StationStatus(fault_code=150))
    assert [e["event"] for e in logs if e["event"].startswith("opcua_alarm")] == ["opcua_alarm_unknown_fault"]
    assert server._alarms is not None and server._alarms.book.latched is FaultCode.NONE


async def test_a_malformed_acknowledge_is_refused_with_a_status(server: OpcUaServer) -> None:
    await server.show_status(StationStatus(fault_code=204))
    async with client(server.endpoint_url, "op", "op-pw") as c:
        _, root = await station(c)
        cond = c.get_node(ua.NodeId(alarm_key(FaultCode.AXIS_LIMIT_SWITCH), 1))
        with pytest.raises(ua.uaerrors.BadInvalidArgument):
            await cond.call_method(ACK, ua.Variant(7, ua.VariantType.Int32), ua.LocalizedText("x"))
        with pytest.raises(ua.uaerrors.BadInvalidArgument):
            await cond.call_method(ACK, ua.Variant(b"only-one", ua.VariantType.ByteString))
        with pytest.raises(ua.uaerrors.BadNodeIdUnknown):
            await root.call_method(ACK, ua.Variant(b"x", ua.VariantType.ByteString), ua.LocalizedText(""))
    assert (
        server._alarms is not None and not server._alarms.book.conditions[FaultCode.AXIS_LIMIT_SWITCH].acked
    )
