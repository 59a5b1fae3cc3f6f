"""The Sparkplug B payload: the Eclipse Tahu ``sparkplug_b.proto`` messages, built in code.

The descriptor is assembled with `google.protobuf.descriptor_pb2` instead of shipping `protoc`
output, so no generated file ties the package to one protobuf release (generated code refuses a
runtime older than its generator).  Field numbers and types are Tahu's (Sparkplug 3.0, package
``org.eclipse.tahu.protobuf``), checked in tests/fleet/test_payload.py against bytes written by
hand from the specification.  The parts the station and the fleet host use are built: `Payload`,
`Metric`, `MetaData`, `PropertySet` and `PropertyValue`; data sets and templates are left out
(another node's message that carries them still decodes: protobuf keeps what it does not know as
unknown fields).

`encode` and `decode` turn the plain `Metric` / `Payload` dataclasses below into bytes and back;
`PayloadError` names what is wrong with bytes that are not a Sparkplug B payload.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

from edge.errors import EdgeError

PACKAGE = "org.eclipse.tahu.protobuf"


class PayloadError(EdgeError, ValueError):
    """Bytes that are not a Sparkplug B payload, or a metric that cannot be encoded."""


class DataType(IntEnum):
    """Sparkplug 3.0 metric and property data types (spec section 6.4.16)."""

    INT8 = 1
    INT16 = 2
    INT32 = 3
    INT64 = 4
    UINT8 = 5
    UINT16 = 6
    UINT32 = 7
    UINT64 = 8
    FLOAT = 9
    DOUBLE = 10
    BOOLEAN = 11
    STRING = 12
    DATETIME = 13
    TEXT = 14
    UUID = 15
    BYTES = 17
    PROPERTY_SET = 20


_INT_TYPES = {DataType.INT8: 8, DataType.INT16: 16, DataType.INT32: 32}
_UINT_TYPES = {DataType.UINT8: 8, DataType.UINT16: 16, DataType.UINT32: 32}
_STRING_TYPES = {DataType.STRING, DataType.TEXT, DataType.UUID}

# -- the descriptor ----------------------------------------------------------------------------------

_F = descriptor_pb2.FieldDescriptorProto
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_KINDS = {
    "uint32": _F.TYPE_UINT32,
    "uint64": _F.TYPE_UINT64,
    "float": _F.TYPE_FLOAT,
    "double": _F.TYPE_DOUBLE,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

#: message -> (field name, number, type or message name, repeated, oneof); proto2 as in Tahu.
_MESSAGES: dict[str, list[tuple[str, int, str, bool, str | None]]] = {
    "Payload": [
        ("timestamp", 1, "uint64", False, None),
        ("metrics", 2, "Payload.Metric", True, None),
        ("seq", 3, "uint64", False, None),
        ("uuid", 4, "string", False, None),
        ("body", 5, "bytes", False, None),
    ],
    "Payload.PropertyValue": [
        ("type", 1, "uint32", False, None),
        ("is_null", 2, "bool", False, None),
        ("int_value", 3, "uint32", False, "value"),
        ("long_value", 4, "uint64", False, "value"),
        ("float_value", 5, "float", False, "value"),
        ("double_value", 6, "double", False, "value"),
        ("boolean_value", 7, "bool", False, "value"),
        ("string_value", 8, "string", False, "value"),
        ("propertyset_value", 9, "Payload.PropertySet", False, "value"),
    ],
    "Payload.PropertySet": [
        ("keys", 1, "string", True, None),
        ("values", 2, "Payload.PropertyValue", True, None),
    ],
    "Payload.MetaData": [
        ("is_multi_part", 1, "bool", False, None),
        ("content_type", 2, "string", False, None),
        ("size", 3, "uint64", False, None),
        ("seq", 4, "uint64", False, None),
        ("file_name", 5, "string", False, None),
        ("file_type", 6, "string", False, None),
        ("md5", 7, "string", False, None),
        ("description", 8, "string", False, None),
    ],
    "Payload.Metric": [
        ("name", 1, "string", False, None),
        ("alias", 2, "uint64", False, None),
        ("timestamp", 3, "uint64", False, None),
        ("datatype", 4, "uint32", False, None),
        ("is_historical", 5, "bool", False, None),
        ("is_transient", 6, "bool", False, None),
        ("is_null", 7, "bool", False, None),
        ("metadata", 8, "Payload.MetaData", False, None),
        ("properties", 9, "Payload.PropertySet", False, None),
        ("int_value", 10, "uint32", False, "value"),
        ("long_value", 11, "uint64", False, "value"),
        ("float_value", 12, "float", False, "value"),
        ("double_value", 13, "double", False, "value"),
        ("boolean_value", 14, "bool", False, "value"),
        ("string_value", 15, "string", False, "value"),
        ("bytes_value", 16, "bytes", False, "value"),
    ],
}


def _build() -> Any:
    fdp = descriptor_pb2.FileDescriptorProto(
        name="edge/fleet/sparkplug_b.proto", package=PACKAGE, syntax="proto2"
    )
    top = fdp.message_type.add(name="Payload")
    nested = {"Payload": top}
    for full in _MESSAGES:
        if full != "Payload":
            nested[full] = top.nested_type.add(name=full.split(".", 1)[1])
    for full, fields in _MESSAGES.items():
        msg = nested[full]
        oneofs: dict[str, int] = {}
        for fname, number, kind, repeated, oneof in fields:
            f = msg.field.add(name=fname, number=number, label=_REP if repeated else _OPT)
            if kind in _KINDS:
                f.type = _KINDS[kind]
            else:
                f.type = _F.TYPE_MESSAGE
                f.type_name = f".{PACKAGE}.{kind}"
            if oneof is not None:
                if oneof not in oneofs:
                    oneofs[oneof] = len(msg.oneof_decl)
                    msg.oneof_decl.add(name=oneof)
                f.oneof_index = oneofs[oneof]
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.Payload"))


PayloadMessage: Any = _build()

# -- plain values ------------------------------------------------------------------------------------

Value = bool | int | float | str | bytes | None


@dataclass(frozen=True)
class Metric:
    """One Sparkplug metric.  ``value`` None is sent as ``is_null``; ``name`` may be left out of
    data messages once a birth has given the ``alias``."""

    name: str | None
    datatype: DataType
    value: Value
    alias: int | None = None
    timestamp_ms: int | None = None
    is_historical: bool = False
    properties: Mapping[str, tuple[DataType, Value]] = field(default_factory=dict)


@dataclass(frozen=True)
class Payload:
    timestamp_ms: int
    metrics: Sequence[Metric]
    seq: int | None = None  # None: STATE-like payloads without a sequence (NDEATH has none)


def _set_value(target: Any, datatype: DataType, value: Value, what: str) -> None:
    """Put ``value`` into the oneof of a Metric or PropertyValue message by Sparkplug's type rules."""
    if value is None:
        target.is_null = True
        return
    try:
        if datatype in _INT_TYPES:
            bits = _INT_TYPES[datatype]
            v = int(value)
            if not -(1 << (bits - 1)) <= v < 1 << (bits - 1):
                raise ValueError(f"{v} does not fit {datatype.name}")
            target.int_value = v & 0xFFFFFFFF
        elif datatype is DataType.INT64:
            v = int(value)
            if not -(1 << 63) <= v < 1 << 63:
                raise ValueError(f"{v} does not fit INT64")
            target.long_value = v & 0xFFFFFFFFFFFFFFFF
        elif datatype in _UINT_TYPES:
            v = int(value)
            if not 0 <= v < 1 << _UINT_TYPES[datatype]:
                raise ValueError(f"{v} does not fit {datatype.name}")
            target.int_value = v
        elif datatype in (DataType.UINT64, DataType.DATETIME):
            v = int(value)
            if not 0 <= v < 1 << 64:
                raise ValueError(f"{v} does not fit {datatype.name}")
            target.long_value = v
        elif datatype in (DataType.FLOAT, DataType.DOUBLE):
            f = float(value)
            if not math.isfinite(f):
                raise ValueError(f"{f} is not a finite number")
            if datatype is DataType.FLOAT:
                target.float_value = f
            else:
                target.double_value = f
        elif datatype is DataType.BOOLEAN:
            if not isinstance(value, bool):
                raise ValueError(f"{value!r} is not a boolean")
            target.boolean_value = value
        elif datatype in _STRING_TYPES:
            if not isinstance(value, str):
                raise ValueError(f"{value!r} is not a string")
            target.string_value = value
        elif datatype is DataType.BYTES and hasattr(target, "bytes_value"):
            if not isinstance(value, bytes):
                raise ValueError(f"{value!r} is not bytes")
            target.bytes_value = value
        else:
            raise ValueError(f"data type {datatype.name} is not supported here")
    except (TypeError, ValueError) as exc:
        raise PayloadError(f"sparkplug metric {what}: {exc}") from None


def _get_value(source: Any, datatype: int, what: str) -> Value:
    if source.is_null:
        return None
    kind = source.WhichOneof("value")
    if kind is None:
        return None
    raw = getattr(source, kind)
    try:
        dt = DataType(datatype)
    except ValueError:
        return raw if isinstance(raw, bool | int | float | str | bytes) else None
    if dt in _INT_TYPES and kind == "int_value":
        bits = _INT_TYPES[dt]
        raw &= (1 << bits) - 1
        return raw - (1 << bits) if raw >= 1 << (bits - 1) else raw
    if dt is DataType.INT64 and kind == "long_value":
        return raw - (1 << 64) if raw >= 1 << 63 else raw
    if isinstance(raw, bool | int | float | str | bytes):
        return raw
    raise PayloadError(f"sparkplug metric {what}: a {kind} value is not supported here")


def encode(payload: Payload) -> bytes:
    """The payload's Sparkplug B bytes."""
    msg = PayloadMessage(timestamp=payload.timestamp_ms)
    if payload.seq is not None:
        if not 0 <= payload.seq <= 255:
            raise PayloadError(f"sparkplug payload: seq {payload.seq} is not 0..255")
        msg.seq = payload.seq
    for m in payload.metrics:
        what = m.name or f"alias {m.alias}"
        out = msg.metrics.add()
        if m.name is not None:
            out.name = m.name
        if m.alias is not None:
            out.alias = m.alias
        if m.timestamp_ms is not None:
            out.timestamp = m.timestamp_ms
        out.datatype = int(m.datatype)
        if m.is_historical:
            out.is_historical = True
        _set_value(out, m.datatype, m.value, what)
        for key, (dt, value) in m.properties.items():
            out.properties.keys.append(key)
            pv = out.properties.values.add(type=int(dt))
            _set_value(pv, dt, value, f"{what} property {key}")
    return bytes(msg.SerializeToString())


def decode(data: bytes) -> Payload:
    """A Sparkplug B payload from its bytes; `PayloadError` when they are not one."""
    msg = PayloadMessage()
    try:
        msg.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise PayloadError(f"not a Sparkplug B payload ({len(data)} bytes): {exc}") from None
    if not msg.HasField("timestamp"):
        raise PayloadError(f"not a Sparkplug B payload ({len(data)} bytes): no timestamp")
    metrics = []
    for i, m in enumerate(msg.metrics):
        what = m.name if m.HasField("name") else (f"alias {m.alias}" if m.HasField("alias") else f"#{i}")
        props: dict[str, tuple[DataType, Value]] = {}
        if m.HasField("properties"):
            ps = m.properties
            if len(ps.keys) != len(ps.values):
                n_keys, n_values = len(ps.keys), len(ps.values)
                raise PayloadError(f"sparkplug metric {what}: {n_keys} property keys, {n_values} values")
            for key, pv in zip(ps.keys, ps.values, strict=True):
                props[key] = (_datatype(pv.type, f"{what} property {key}"), _get_value(pv, pv.type, what))
        metrics.append(
            Metric(
                name=m.name if m.HasField("name") else None,
                datatype=_datatype(m.datatype, what),
                value=_get_value(m, m.datatype, what),
                alias=m.alias if m.HasField("alias") else None,
                timestamp_ms=m.timestamp if m.HasField("timestamp") else None,
                is_historical=m.is_historical,
                properties=props,
            )
        )
    return Payload(timestamp_ms=msg.timestamp, metrics=metrics, seq=msg.seq if msg.HasField("seq") else None)


def _datatype(value: int, what: str) -> DataType:
    try:
        return DataType(value)
    except ValueError:
        raise PayloadError(f"sparkplug metric {what}: unknown data type {value}") from None


__all__ = ["DataType", "Metric", "Payload", "PayloadError", "PayloadMessage", "decode", "encode"]
