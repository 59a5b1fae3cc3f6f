"""The OPC UA address space is the model table: NodeIds, browse paths, types, units, enum strings."""

from __future__ import annotations

from collections.abc import AsyncIterator
from datetime import UTC, datetime
from pathlib import Path

import pytest
from asyncua import ua

from edge import __version__
from edge.faults import FaultCode
from edge.fieldbus.base import StationStatus
from edge.fieldbus.opcua_build import unece_unit_id
from edge.fieldbus.opcua_model import (
    ALARM_CODES,
    IDENTIFICATION,
    MODEL,
    MODEL_URI,
    REASON_STRINGS,
    ROOT,
    STATUS_STRINGS,
    UNITS,
    alarm_key,
    markdown,
    permissive_key,
)
from edge.fieldbus.opcua_nodesets import DI_URI, MACHINERY_URI
from edge.fieldbus.opcua_server import OpcUaServer
from edge.results import ReasonCode, ResultStatus
from edge.safety.interlock import Permissive
from tests.fieldbus.helpers import result
from tests.fieldbus.opcua_helpers import STATION, client, free_port, running_server, station

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]

DOC = Path(__file__).parents[2] / "docs" / "fieldbus.md"


@pytest.fixture(scope="module")
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture(scope="module")
async def server(tmp_path_factory: pytest.TempPathFactory) -> AsyncIterator[OpcUaServer]:
    async with running_server(tmp_path_factory.mktemp("state")) as s:
        yield s


def test_the_model_table_is_the_one_in_the_docs() -> None:
    assert markdown() in DOC.read_text(encoding="utf-8"), "run `python -m edge.fieldbus.opcua_model`"
    assert f"`{MODEL_URI}`" in DOC.read_text(encoding="utf-8")


def test_keys_are_unique_and_every_parent_is_an_object() -> None:
    keys = [n.key for n in MODEL]
    assert len(keys) == len(set(keys))
    objects = {n.key for n in MODEL if n.kind == "object"} | {ROOT}
    assert all(n.parent in objects for n in MODEL)
    assert STATUS_STRINGS == ("none", "ok", "rejected", "failed")
    assert [ResultStatus.from_slug(s).code for s in STATUS_STRINGS] == [0, 1, 2, 3]
    assert [int(ReasonCode.from_slug(s)) for s in REASON_STRINGS] == list(range(len(REASON_STRINGS)))


async def test_every_node_has_the_string_node_id_and_browse_path_of_the_model(server: OpcUaServer) -> None:
    async with client(server.endpoint_url) as c:
        ns, root = await station(c)
        assert root.nodeid == ua.NodeId(ROOT, ns)
        assert (await c.get_namespace_array())[ns] == MODEL_URI
        for spec in MODEL:
            node = await root.get_child([f"{ns}:{part}" for part in spec.key.split(".")])
            assert node.nodeid == ua.NodeId(spec.key, ns), spec.key
            expected_class = {"object": ua.NodeClass.Object, "method": ua.NodeClass.Method}
            assert await node.read_node_class() == expected_class.get(spec.kind, ua.NodeClass.Variable)
        children = await root.get_children()
        assert {(await n.read_browse_name()).Name for n in children} == {
            "Identification", "Alarms", *(n.key for n in MODEL if "." not in n.key)
        }  # fmt: skip


async def test_the_same_node_ids_on_another_station_and_after_a_restart(
    server: OpcUaServer, tmp_path: Path
) -> None:
    async def ids(s: OpcUaServer) -> list[str]:
        async with client(s.endpoint_url) as c:
            ns, root = await station(c)
            uris = await c.get_namespace_array()
            found = []
            for spec in MODEL:
                node = await root.get_child([f"{ns}:{p}" for p in spec.key.split(".")])
                found.append(f"{uris[node.nodeid.NamespaceIndex]};s={node.nodeid.Identifier}")
            return found

    first = await ids(server)
    assert first == [f"{MODEL_URI};s={n.key}" for n in MODEL]
    cfg = server.cfg.model_copy(update={"port": free_port()})
    other = OpcUaServer(cfg, "another-station", tmp_path)
    await other.start(lambda e: None)
    try:
        assert await ids(other) == first
    finally:
        await other.aclose()


async def test_dimensions_are_analog_items_with_range_and_units(server: OpcUaServer) -> None:
    async with client(server.endpoint_url) as c:
        ns, _ = await station(c)
        for spec in (n for n in MODEL if n.kind == "analog"):
            node = c.get_node(ua.NodeId(spec.key, ns))
            typedef = await node.read_type_definition()
            assert typedef == ua.NodeId(ua.ObjectIds.AnalogItemType), spec.key
            eu = await c.get_node(ua.NodeId(f"{spec.key}.EngineeringUnits", ns)).read_value()
            assert eu.UnitId == unece_unit_id(UNITS[spec.unit][0])
            rng = await c.get_node(ua.NodeId(f"{spec.key}.EURange", ns)).read_value()
            assert (rng.Low, rng.High) == spec.eu_range
        assert unece_unit_id("MMT") == 5066068


async def test_status_and_reason_carry_enum_strings_from_results(server: OpcUaServer) -> None:
    async with client(server.endpoint_url) as c:
        ns, _ = await station(c)
        for key, strings in (
            ("Measurement.Status", STATUS_STRINGS),
            ("Measurement.ReasonCode", REASON_STRINGS),
        ):
            node = c.get_node(ua.NodeId(key, ns))
            assert await node.read_type_definition() == ua.NodeId(ua.ObjectIds.MultiStateDiscreteType)
            enum = await c.get_node(ua.NodeId(f"{key}.EnumStrings", ns)).read_value()
            assert [t.Text for t in enum] == list(strings)
        assert "low_confidence" in REASON_STRINGS and "bag_partial" in REASON_STRINGS


async def test_every_value_write_carries_its_source_timestamp(server: OpcUaServer) -> None:
    r = result(7)
    await server.show_result(r)
    async with client(server.endpoint_url) as c:
        ns, _ = await station(c)
        for key in ("Measurement.Length", "Measurement.Status", "Measurement.Sequence"):
            dv = await c.get_node(ua.NodeId(key, ns)).read_data_value()
            assert dv.SourceTimestamp == r.timestamp, key
        status = await c.get_node(ua.NodeId("Measurement.Status", ns)).read_value()
        assert status == ResultStatus.OK.code
        revision = await c.get_node(ua.NodeId("Identification.SoftwareRevision", ns)).read_data_value()
        assert revision.SourceTimestamp is not None and revision.SourceTimestamp <= datetime.now(UTC)
        await server.show_status(StationStatus(rig_angle_deg=12.5))
        angle = await c.get_node(ua.NodeId("Rig.Angle", ns)).read_data_value()
        assert angle.SourceTimestamp is not None and angle.SourceTimestamp > r.timestamp


async def test_machinery_identification_and_build_info_name_the_product(server: OpcUaServer) -> None:
    async with client(server.endpoint_url) as c:
        ns, root = await station(c)
        di = await c.get_namespace_index(DI_URI)
        machinery = await c.get_namespace_index(MACHINERY_URI)
        ident = await root.get_child([f"{di}:Identification"])
        assert ident.nodeid == ua.NodeId("Identification", ns)
        assert await ident.read_type_definition() == ua.NodeId(1012, machinery)  # MachineIdentificationType
        values = {}
        for name in IDENTIFICATION:
            v = await (await ident.get_child([f"{di}:{name}"])).read_value()
            values[name] = v.Text if isinstance(v, ua.LocalizedText) else v
        assert values == {
            "Manufacturer": "edge-bagdim", "Model": "edge-bagdim dimensioner", "ProductCode": "edge-bagdim",
            "SerialNumber": STATION, "SoftwareRevision": __version__,
            "ProductInstanceUri": f"urn:edge:{STATION}",
        }  # fmt: skip
        build = await c.get_node(ua.NodeId(ua.ObjectIds.Server_ServerStatus_BuildInfo)).read_value()
        assert (build.ProductName, build.ManufacturerName, build.SoftwareVersion) == (
            "edge-bagdim dimensioner", "edge-bagdim", __version__,
        )  # fmt: skip
        assert "FreeOpcUa" not in f"{build}"
        assert build.BuildDate <= datetime.now(UTC)


async def test_alarm_conditions_live_in_the_stations_own_namespace(server: OpcUaServer) -> None:
    async with client(server.endpoint_url) as c:
        ns, root = await station(c)
        own = await c.get_namespace_index(f"urn:edge:{STATION}")
        assert own == 1 and own != ns
        alarms = await root.get_child([f"{own}:Alarms"])
        ids = {n.nodeid for n in await alarms.get_children()}
        assert ids == {ua.NodeId(alarm_key(code), own) for code in ALARM_CODES}
        assert alarm_key(FaultCode.AXIS_STALL) == "Alarms.AxisStall"


async def test_all_six_permissives_are_shown(server: OpcUaServer) -> None:
    held = {p.value: p is not Permissive.CONVEYOR_STOPPED for p in Permissive}
    await server.show_status(StationStatus(permissives=held))
    async with client(server.endpoint_url) as c:
        ns, _ = await station(c)
        shown = {p.value: await c.get_node(ua.NodeId(permissive_key(p), ns)).read_value() for p in Permissive}
    assert shown == held and len(shown) == 6
    assert permissive_key(Permissive.PLC_HEARTBEAT_FRESH) == "State.Permissives.PlcHeartbeatFresh"


async def test_the_plcs_tracking_id_and_the_clock_flag_come_with_the_result(server: OpcUaServer) -> None:
    from dataclasses import replace

    async with client(server.endpoint_url) as c:
        ns, _ = await station(c)
        for tracking_id, synced in ((4_000_000_123, True), (0, None)):
            await server.show_result(replace(result(8), tracking_id=tracking_id, clock_synced=synced))
            tid = await c.get_node(ua.NodeId("Measurement.TrackingId", ns)).read_value()
            clock = await c.get_node(ua.NodeId("Measurement.ClockSynced", ns)).read_value()
            assert (tid, clock) == (tracking_id, bool(synced))  # not known (an older row): not synced
