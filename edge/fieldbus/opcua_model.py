"""The station's OPC UA model, as data: every node's string NodeId, browse path, type and unit.

One table, written once: the server builds its nodes from it (`edge.fieldbus.opcua_build`), the
test asserts the server's NodeIds and browse paths against it, and ``python -m
edge.fieldbus.opcua_model`` prints the table docs/fieldbus.md carries.

NodeIds are strings in the model namespace `MODEL_URI`, the same on every station and in every
release: a node's identifier is its browse path below the station object, dotted
(``nsu=urn:edge-bagdim:dimensioner:model;s=Measurement.Length``), so an Ignition or Kepware UDT
made on one station binds on any other, and survives an upgrade.  The station's own namespace,
its application URI ``urn:edge:<station name>`` (index 1), holds only what is one station's: the
alarm conditions (`alarm_key`), whose ConditionIds an alarm server gathering several stations
must tell apart.  Browse names are in the model namespace, except the Machinery ones
(``Identification``, in DI's).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Literal

from edge.faults import FaultCode
from edge.fieldbus.base import DIMENSION_MAX_MM, INTERLOCK_NAMES
from edge.packml import Command
from edge.results import DIMENSIONS, ReasonCode, ResultStatus
from edge.safety.interlock import Permissive

MODEL_URI = "urn:edge-bagdim:dimensioner:model"
PRODUCT_URI = "urn:edge-bagdim"
PRODUCT_NAME = "edge-bagdim dimensioner"
MANUFACTURER = "edge-bagdim"

#: The station object's NodeId and browse name; it is found at Objects/Machines/Dimensioner.
ROOT = "Dimensioner"

Kind = Literal["object", "analog", "enum", "value", "method"]


@dataclass(frozen=True)
class ModelNode:
    """One node below the station object (``key`` is its NodeId and its dotted browse path)."""

    key: str
    kind: Kind
    datatype: str = ""  # an OPC UA built-in type name (``Double``, ``UInt32``, ...)
    unit: str = ""  # a key of `UNITS` (analog items)
    eu_range: tuple[float, float] = (0.0, 0.0)  # EURange (analog items)
    enum_strings: tuple[str, ...] = ()  # EnumStrings, indexed by value (enum items)
    historized: bool = False  # HistoryRead serves it from the journal

    @property
    def browse_name(self) -> str:
        return self.key.rsplit(".", 1)[-1]

    @property
    def parent(self) -> str:
        return self.key.rsplit(".", 1)[0] if "." in self.key else ROOT


#: UNECE Rec. 20 common code, display name and description of each unit the model uses.
UNITS: dict[str, tuple[str, str, str]] = {
    "mm": ("MMT", "mm", "millimetre"),
    "L": ("LTR", "l", "litre"),
    "ms": ("C26", "ms", "millisecond"),
    "deg": ("DD", "°", "degree [unit of angle]"),
}

STATUS_STRINGS = tuple(s.slug for s in sorted(ResultStatus, key=lambda s: s.code))
REASON_STRINGS = tuple(r.slug for r in sorted(ReasonCode))
VOLUME_MAX_L = DIMENSION_MAX_MM**3 / 1e6

#: The PackTags commands, as methods on the station object (PackTags CntrlCmd 1 Reset ... 9 Clear).
COMMANDS: tuple[Command, ...] = tuple(sorted(Command))


def camel(name: str) -> str:
    """``motor_ready`` -> ``MotorReady``."""
    return "".join(part.title() for part in name.split("_"))


def permissive_key(p: Permissive) -> str:
    return f"State.Permissives.{camel(p.value)}"


def alarm_key(code: FaultCode) -> str:
    """The alarm condition's NodeId (in the station's own namespace), e.g. ``Alarms.AxisStall``."""
    return f"Alarms.{camel(code.name.lower())}"


ALARM_CODES: tuple[FaultCode, ...] = tuple(c for c in FaultCode if c is not FaultCode.NONE)


def _measurement() -> list[ModelNode]:
    nodes = [ModelNode("Measurement", "object")]
    for dim in DIMENSIONS:
        name = f"Measurement.{dim.title()}"
        nodes += [
            ModelNode(name, "analog", "Double", "mm", (0.0, DIMENSION_MAX_MM), historized=True),
            ModelNode(f"{name}Uncertainty", "analog", "Double", "mm", (0.0, DIMENSION_MAX_MM)),
            ModelNode(f"{name}Evidence", "value", "String"),
        ]
    return [
        *nodes,
        ModelNode("Measurement.Volume", "analog", "Double", "L", (0.0, VOLUME_MAX_L), historized=True),
        ModelNode("Measurement.Sequence", "value", "UInt32"),
        ModelNode("Measurement.TrackingId", "value", "UInt32"),
        ModelNode("Measurement.Timestamp", "value", "DateTime"),
        ModelNode("Measurement.ClockSynced", "value", "Boolean"),
        ModelNode("Measurement.Status", "enum", "UInt32", enum_strings=STATUS_STRINGS, historized=True),
        ModelNode("Measurement.ReasonCode", "enum", "UInt32", enum_strings=REASON_STRINGS, historized=True),
    ]


def _state() -> list[ModelNode]:
    return [
        ModelNode("State", "object"),
        ModelNode("State.StateCurrent", "value", "Int32"),
        ModelNode("State.StateName", "value", "String"),
        ModelNode("State.UnitMode", "value", "Int32"),
        ModelNode("State.FaultCode", "value", "UInt16"),
        ModelNode("State.FaultText", "value", "String"),
        ModelNode("State.Interlocks", "object"),
        *(ModelNode(f"State.Interlocks.{camel(n)}", "value", "Boolean") for n in INTERLOCK_NAMES),
        ModelNode("State.Permissives", "object"),
        *(ModelNode(permissive_key(p), "value", "Boolean") for p in Permissive),
    ]


def _rest() -> list[ModelNode]:
    return [
        ModelNode("Rig", "object"),
        ModelNode("Rig.Angle", "analog", "Double", "deg", (-180.0, 180.0)),
        ModelNode("Rig.Homed", "value", "Boolean"),
        ModelNode("Fleet", "object"),  # the Sparkplug B link ([sparkplug], docs/fleet.md)
        ModelNode("Fleet.SparkplugState", "value", "String"),
        ModelNode("Fleet.Backlog", "value", "UInt32"),
        ModelNode("Statistics", "object"),
        ModelNode("Statistics.BagsMeasured", "value", "UInt32"),
        ModelNode("Statistics.BagsRejected", "value", "UInt32"),
        ModelNode("Statistics.BagsFailed", "value", "UInt32"),
        ModelNode("Statistics.LastCycleTime", "analog", "Double", "ms", (0.0, 4294967295.0)),
        *(ModelNode(c.name.title(), "method") for c in COMMANDS),
        ModelNode("Trigger", "method"),
    ]


MODEL: tuple[ModelNode, ...] = (*_measurement(), *_state(), *_rest())
BY_KEY: dict[str, ModelNode] = {n.key: n for n in MODEL}

#: What the Machinery Identification object carries (DI browse names; values set at start).
IDENTIFICATION: tuple[str, ...] = (
    "Manufacturer",
    "Model",
    "ProductCode",
    "SerialNumber",
    "SoftwareRevision",
    "ProductInstanceUri",
)


def markdown() -> str:
    """The node table for docs/fieldbus.md."""
    rows = ["| NodeId (`s=`) | Browse path below `Objects/Machines/Dimensioner` | Kind | Type | Unit |"]
    rows.append("| --- | --- | --- | --- | --- |")
    for n in MODEL:
        path = n.key.replace(".", "/")
        kind = {"analog": "AnalogItem", "enum": "MultiStateDiscrete"}.get(n.kind, n.kind)
        hist = ", history" if n.historized else ""
        unit = UNITS[n.unit][0] if n.unit else ""
        rows.append(f"| `{n.key}` | {path} | {kind}{hist} | {n.datatype} | {unit} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    sys.stdout.write(markdown())
