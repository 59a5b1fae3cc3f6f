"""Build the station's nodes on an asyncua server from the model table (`edge.fieldbus.opcua_model`).

Every node gets the string NodeId the table gives it, in the model namespace; the station object
sits in Machinery's ``Machines`` folder with a Machinery ``Identification``.  Dimensions are
AnalogItemType (EURange, EngineeringUnits), status and reason MultiStateDiscreteType (EnumStrings
from `edge.results`), and no variable is writable by anybody.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, cast

from asyncua import Node, Server, ua
from asyncua.common.instantiate_util import instantiate

from edge.fieldbus.opcua_model import (
    IDENTIFICATION,
    MODEL,
    ROOT,
    UNITS,
    ModelNode,
)
from edge.fieldbus.opcua_nodesets import DI_URI, MACHINERY_URI

#: UNECE Rec. 20 units, encoded as OPC UA Part 8 prescribes (one byte per character).
UNECE_NAMESPACE = "http://www.opcfoundation.org/UA/units/un/cefact"

MACHINES_FOLDER = 1001  # Machinery's Objects/Machines
MACHINE_IDENTIFICATION_TYPE = 1012

_INITIAL: dict[str, Any] = {
    "Double": 0.0,
    "UInt32": 0,
    "UInt16": 0,
    "Int32": 0,
    "String": "",
    "Boolean": False,
    "DateTime": datetime(1970, 1, 1, tzinfo=UTC),
}


def unece_unit_id(code: str) -> int:
    uid = 0
    for ch in code:
        uid = (uid << 8) | ord(ch)
    return uid


def eu_information(unit: str) -> ua.EUInformation:
    code, display, description = UNITS[unit]
    return ua.EUInformation(
        NamespaceUri=UNECE_NAMESPACE,
        UnitId=unece_unit_id(code),
        DisplayName=ua.LocalizedText(display),
        Description=ua.LocalizedText(description),
    )


def nid(identifier: int | str, ns: int = 0) -> ua.NodeId:
    """A NodeId: numeric or string ``identifier`` in namespace ``ns`` (default: OPC UA's own)."""
    ident = ua.String(identifier) if isinstance(identifier, str) else ua.Int32(identifier)
    return ua.NodeId(ident, ua.Int16(ns))


def ua_time(t: datetime) -> ua.DateTime:
    """A timestamp as asyncua's DataValue types it (it takes any aware datetime)."""
    return cast(ua.DateTime, t)


def status(code: int) -> ua.StatusCode:
    return ua.StatusCode(ua.UInt32(code))


@dataclass
class BuiltModel:
    """The nodes made, by model key, and the namespace indexes they live in."""

    ns: int
    nodes: dict[str, Node]
    root: Node


MethodFactory = Callable[[str], Any]


async def build_model(
    server: Server, ns: int, station_name: str, identification: dict[str, str], methods: MethodFactory
) -> BuiltModel:
    """Make the station object and every model node (``methods(key)`` gives each method's callback)."""
    machinery = await server.get_namespace_index(MACHINERY_URI)
    machines = server.get_node(nid(MACHINES_FOLDER, machinery))
    root = await machines.add_object(nid(ROOT, ns), ua.QualifiedName(ROOT, ns))
    await root.write_attribute(
        ua.AttributeIds.DisplayName, ua.DataValue(ua.Variant(ua.LocalizedText(station_name)))
    )
    built = BuiltModel(ns, {ROOT: root}, root)
    await _identification(server, root, ns, identification)
    for spec in MODEL:
        parent = built.nodes[spec.parent]
        if spec.kind == "object":
            built.nodes[spec.key] = await parent.add_object(
                nid(spec.key, ns), ua.QualifiedName(spec.browse_name, ns)
            )
        elif spec.kind == "method":
            built.nodes[spec.key] = await _method(parent, ns, spec.key, methods(spec.key))
        else:
            built.nodes[spec.key] = await _variable(server, parent, ns, spec)
    return built


async def _identification(server: Server, root: Node, ns: int, values: dict[str, str]) -> None:
    """Machinery's MachineIdentification (DI browse names), its values set and read-only."""
    di = await server.get_namespace_index(DI_URI)
    machinery = await server.get_namespace_index(MACHINERY_URI)
    type_node = server.get_node(nid(MACHINE_IDENTIFICATION_TYPE, machinery))
    ident, *_ = await instantiate(
        root, type_node, nid("Identification", ns), ua.QualifiedName("Identification", di),
        instantiate_optional=False,
    )  # fmt: skip
    for name in IDENTIFICATION:
        try:
            node = await ident.get_child([f"{di}:{name}"])
        except ua.uaerrors.BadNoMatch:
            node = await ident.add_property(nid(f"Identification.{name}", ns), ua.QualifiedName(name, di), "")
        value = values[name]
        vtype = await node.read_data_type_as_variant_type()
        shown = ua.LocalizedText(value) if vtype == ua.VariantType.LocalizedText else value
        now = ua_time(datetime.now(UTC))
        await node.write_value(
            ua.DataValue(ua.Variant(shown, vtype), SourceTimestamp=now, ServerTimestamp=now)
        )


async def _method(
    parent: Node, ns: int, key: str, call: tuple[Any, list[ua.Argument], list[ua.Argument]]
) -> Node:
    func, inputs, outputs = call
    return await parent.add_method(
        nid(key, ns), ua.QualifiedName(key.rsplit(".", 1)[-1], ns), func, inputs, outputs
    )


async def _variable(server: Server, parent: Node, ns: int, spec: ModelNode) -> Node:
    vtype = getattr(ua.VariantType, spec.datatype)
    typedef = {
        "analog": ua.ObjectIds.AnalogItemType,
        "enum": ua.ObjectIds.MultiStateDiscreteType,
    }.get(spec.kind, ua.ObjectIds.BaseDataVariableType)
    item = ua.AddNodesItem()
    item.RequestedNewNodeId = nid(spec.key, ns)
    item.BrowseName = ua.QualifiedName(spec.browse_name, ns)
    item.NodeClass = ua.NodeClass.Variable
    item.ParentNodeId = parent.nodeid
    item.ReferenceTypeId = nid(ua.ObjectIds.HasComponent)
    item.TypeDefinition = nid(typedef)
    attrs = ua.VariableAttributes()
    attrs.DisplayName = ua.LocalizedText(spec.browse_name)
    attrs.Description = ua.LocalizedText(spec.browse_name)
    attrs.DataType = nid(getattr(ua.ObjectIds, spec.datatype))
    attrs.Value = ua.Variant(_INITIAL[spec.datatype], vtype)
    attrs.ValueRank = ua.ValueRank.Scalar
    attrs.WriteMask = attrs.UserWriteMask = 0
    # Read-only for everybody; history from the journal where the model says so.
    access = ua.AccessLevel.CurrentRead.mask | (ua.AccessLevel.HistoryRead.mask if spec.historized else 0)
    attrs.AccessLevel = attrs.UserAccessLevel = access
    attrs.Historizing = spec.historized
    item.NodeAttributes = attrs
    (res,) = await server.iserver.isession.add_nodes([item])
    res.StatusCode.check()
    node = server.get_node(res.AddedNodeId)
    if spec.kind == "analog":
        low, high = spec.eu_range
        await _property(node, ns, spec.key, "EURange", ua.Range(low, high), ua.ObjectIds.Range)
        await _property(
            node, ns, spec.key, "EngineeringUnits", eu_information(spec.unit), ua.ObjectIds.EUInformation
        )
    elif spec.kind == "enum":
        texts = [ua.LocalizedText(s) for s in spec.enum_strings]
        await _property(node, ns, spec.key, "EnumStrings", texts, ua.ObjectIds.LocalizedText)
    return node


async def _property(node: Node, ns: int, key: str, name: str, value: Any, datatype: int) -> None:
    await node.add_property(
        nid(f"{key}.{name}", ns), ua.QualifiedName(name, 0), value, datatype=nid(datatype)
    )
