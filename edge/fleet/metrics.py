"""The station's Sparkplug metrics: one table of names, aliases, data types and units.

Node metrics (NBIRTH/NDATA) carry the station (PackML state, unit mode, fault, bag counters) and
each bag's result; the rig is the node's one device (DBIRTH/DDATA).  A bag is one NDATA message
holding every ``Bag/...`` metric, all stamped with the time its result became final in the journal
(and ``is_historical`` when it is sent from store-and-forward).  Births declare every metric; the
``Bag/...`` ones are null in a birth, so a birth is never mistaken for a bag.

Aliases are unique across the node and its device (spec 3.0, 6.4.6); they are part of the
published interface (docs/fleet.md lists them) and never reused for another metric.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import datetime

from edge import __version__
from edge.fieldbus.base import StationStatus
from edge.fleet.payload import DataType, Metric, Value
from edge.packml import State, UnitMode
from edge.results import DIMENSIONS, BagResult, ReasonCode, ResultStatus


@dataclass(frozen=True)
class MetricDef:
    name: str
    alias: int
    datatype: DataType
    unit: str | None = None
    description: str = ""

    def metric(
        self,
        value: Value,
        *,
        birth: bool = False,
        timestamp_ms: int | None = None,
        historical: bool = False,
    ) -> Metric:
        """This metric with ``value``: named, and with its engUnit, in a birth; by alias after."""
        props = {"engUnit": (DataType.STRING, self.unit)} if birth and self.unit else {}
        return Metric(
            name=self.name if birth else None,
            datatype=self.datatype,
            value=value,
            alias=self.alias,
            timestamp_ms=timestamp_ms,
            is_historical=historical,
            properties=props,
        )


BD_SEQ = MetricDef("bdSeq", 1, DataType.UINT64, description="Birth/death sequence of this MQTT session")
REBIRTH = MetricDef("Node Control/Rebirth", 2, DataType.BOOLEAN, description="True asks for a rebirth")
SOFTWARE = MetricDef("Properties/Software Version", 3, DataType.STRING, description="edge-bagdim release")
JOURNAL = MetricDef(
    "Properties/Journal", 4, DataType.STRING, description="Journal id: with a sequence, names a bag"
)

STATE = MetricDef("PackML/State", 10, DataType.INT32, description="PackTags StateCurrent (6 Execute)")
STATE_NAME = MetricDef("PackML/State Name", 11, DataType.STRING)
MODE = MetricDef("PackML/Unit Mode", 12, DataType.INT32, description="PackTags UnitMode (1 Production)")
MODE_NAME = MetricDef("PackML/Unit Mode Name", 13, DataType.STRING)
FAULT_CODE = MetricDef("Fault/Code", 14, DataType.INT32, description="Latched fault code (0: none)")
FAULT_TEXT = MetricDef("Fault/Text", 15, DataType.STRING)
BAGS_OK = MetricDef("Bags/Ok", 16, DataType.UINT64, description="Results ok in the journal")
BAGS_REJECTED = MetricDef("Bags/Rejected", 17, DataType.UINT64, description="Results rejected in the journal")
BAGS_FAILED = MetricDef("Bags/Failed", 18, DataType.UINT64, description="Results failed in the journal")
READY = MetricDef("Station/Ready", 19, DataType.BOOLEAN, description="Execute, and no bag in the cycle")

BAG_SEQUENCE = MetricDef("Bag/Sequence", 30, DataType.UINT64, description="Journal sequence (not mod 65535)")
BAG_JOURNAL = MetricDef("Bag/Journal", 31, DataType.STRING, description="Journal id the sequence belongs to")
BAG_STATUS = MetricDef("Bag/Status", 32, DataType.STRING, description="ok, rejected or failed")
BAG_REASON = MetricDef("Bag/Reason", 33, DataType.STRING, description="Why not ok (empty when ok)")
BAG_LENGTH = MetricDef("Bag/Length", 34, DataType.DOUBLE, "mm")
BAG_WIDTH = MetricDef("Bag/Width", 35, DataType.DOUBLE, "mm")
BAG_HEIGHT = MetricDef("Bag/Height", 36, DataType.DOUBLE, "mm")
BAG_VOLUME = MetricDef("Bag/Volume", 37, DataType.DOUBLE, "L")
BAG_LENGTH_SIGMA = MetricDef("Bag/Length Uncertainty", 38, DataType.DOUBLE, "mm", "1-sigma")
BAG_WIDTH_SIGMA = MetricDef("Bag/Width Uncertainty", 39, DataType.DOUBLE, "mm", "1-sigma")
BAG_HEIGHT_SIGMA = MetricDef("Bag/Height Uncertainty", 40, DataType.DOUBLE, "mm", "1-sigma")
# UInt64, not UInt32: where a UInt32 goes (int_value, as the spec says, or long_value, as Tahu's own
# libraries and Ignition do) is a known split (eclipse-sparkplug/sparkplug#102); UInt64 has one place.
BAG_CYCLE = MetricDef("Bag/Cycle Time", 41, DataType.UINT64, "ms", "Arrival to journal")
BAG_FINISHED = MetricDef("Bag/Finished At", 42, DataType.DATETIME, description="When the result became final")

RIG_HOMED = MetricDef("Homed", 100, DataType.BOOLEAN)
RIG_ANGLE = MetricDef("Angle", 101, DataType.DOUBLE, "deg")
RIG_MOTOR_READY = MetricDef("Motor Ready", 102, DataType.BOOLEAN)
RIG_BUSY = MetricDef("Busy", 103, DataType.BOOLEAN, description="A bag's cycle runs")

NODE_CONTROL = (BD_SEQ, REBIRTH, SOFTWARE, JOURNAL)
STATUS_METRICS = (STATE, STATE_NAME, MODE, MODE_NAME, FAULT_CODE, FAULT_TEXT, READY)
COUNTER_METRICS = (BAGS_OK, BAGS_REJECTED, BAGS_FAILED)
BAG_METRICS = (
    BAG_SEQUENCE,
    BAG_JOURNAL,
    BAG_STATUS,
    BAG_REASON,
    BAG_LENGTH,
    BAG_WIDTH,
    BAG_HEIGHT,
    BAG_VOLUME,
    BAG_LENGTH_SIGMA,
    BAG_WIDTH_SIGMA,
    BAG_HEIGHT_SIGMA,
    BAG_CYCLE,
    BAG_FINISHED,
)
NODE_METRICS = NODE_CONTROL + STATUS_METRICS + COUNTER_METRICS + BAG_METRICS
DEVICE_METRICS = (RIG_HOMED, RIG_ANGLE, RIG_MOTOR_READY, RIG_BUSY)
ALL_METRICS = NODE_METRICS + DEVICE_METRICS
BY_NAME: Mapping[str, MetricDef] = {m.name: m for m in ALL_METRICS}
BY_ALIAS: Mapping[int, MetricDef] = {m.alias: m for m in ALL_METRICS}
assert len(BY_NAME) == len(BY_ALIAS) == len(ALL_METRICS), "metric names and aliases are unique"


def epoch_ms(ts: datetime) -> int:
    return round(ts.timestamp() * 1000)


@dataclass(frozen=True)
class BagReport:
    """One final journal result as the fleet sees it."""

    journal_id: str
    sequence: int
    finished_at: datetime
    result: BagResult


@dataclass(frozen=True)
class Counters:
    ok: int = 0
    rejected: int = 0
    failed: int = 0

    def plus(self, status: ResultStatus) -> Counters:
        return Counters(
            self.ok + (status is ResultStatus.OK),
            self.rejected + (status is ResultStatus.REJECTED),
            self.failed + (status is ResultStatus.FAILED),
        )


def bag_values(report: BagReport) -> dict[MetricDef, Value]:
    r = report.result
    q = r.quality
    sigma: dict[str, float | None] = {d: None for d in DIMENSIONS}
    if q is not None:
        sigma = {name: round(dq.uncertainty_mm, 3) for name, dq in q}
    cycle = None if r.cycle_time_ms is None else max(0, min(int(r.cycle_time_ms), 0xFFFFFFFF))
    return {
        BAG_SEQUENCE: report.sequence,
        BAG_JOURNAL: report.journal_id,
        BAG_STATUS: r.status.slug,
        BAG_REASON: "" if r.reason is ReasonCode.NONE else r.reason.slug,
        BAG_LENGTH: r.length_mm,
        BAG_WIDTH: r.width_mm,
        BAG_HEIGHT: r.height_mm,
        BAG_VOLUME: r.volume_l,
        BAG_LENGTH_SIGMA: sigma["length"],
        BAG_WIDTH_SIGMA: sigma["width"],
        BAG_HEIGHT_SIGMA: sigma["height"],
        BAG_CYCLE: cycle,
        BAG_FINISHED: epoch_ms(report.finished_at),
    }


def bag_metrics(report: BagReport, *, historical: bool) -> list[Metric]:
    """One bag's NDATA metrics, stamped with the time its result became final."""
    ts = epoch_ms(report.finished_at)
    return [d.metric(v, timestamp_ms=ts, historical=historical) for d, v in bag_values(report).items()]


def status_values(status: StationStatus) -> dict[MetricDef, Value]:
    return {
        STATE: int(status.state),
        STATE_NAME: State(status.state).name.title(),
        MODE: int(status.unit_mode),
        MODE_NAME: UnitMode(status.unit_mode).name.title(),
        FAULT_CODE: status.fault_code,
        FAULT_TEXT: status.fault_text,
        READY: status.ready,
    }


def counter_values(counters: Counters) -> dict[MetricDef, Value]:
    return {BAGS_OK: counters.ok, BAGS_REJECTED: counters.rejected, BAGS_FAILED: counters.failed}


def rig_values(status: StationStatus) -> dict[MetricDef, Value]:
    return {
        RIG_HOMED: status.rig_homed,
        RIG_ANGLE: round(status.rig_angle_deg, 2),
        RIG_MOTOR_READY: bool(status.interlocks.get("motor_ready", False)),
        RIG_BUSY: status.busy,
    }


def birth_metrics(
    *, bd_seq: int, journal_id: str, status: StationStatus, counters: Counters, timestamp_ms: int
) -> list[Metric]:
    """The NBIRTH metrics: every node metric named, with its alias, type and unit; bag metrics null."""
    values: dict[MetricDef, Value] = {
        BD_SEQ: bd_seq,
        REBIRTH: False,
        SOFTWARE: __version__,
        JOURNAL: journal_id,
        **status_values(status),
        **counter_values(counters),
        **dict.fromkeys(BAG_METRICS, None),
    }
    return [d.metric(v, birth=True, timestamp_ms=timestamp_ms) for d, v in values.items()]


def device_birth_metrics(status: StationStatus, timestamp_ms: int) -> list[Metric]:
    return [d.metric(v, birth=True, timestamp_ms=timestamp_ms) for d, v in rig_values(status).items()]


def changed(
    new: Mapping[MetricDef, Value], old: Mapping[MetricDef, Value] | None, timestamp_ms: int
) -> list[Metric]:
    """Report-by-exception: the metrics of ``new`` whose value differs from ``old``."""
    return [d.metric(v, timestamp_ms=timestamp_ms) for d, v in new.items() if old is None or old.get(d) != v]


def resolve(metrics: Iterable[Metric], aliases: Mapping[int, str]) -> dict[str, Metric]:
    """Metrics by name, taking the name from ``aliases`` (learned from a birth) when only an alias is
    sent; a metric whose alias the birth did not declare is left out (the caller asks for a rebirth)."""
    out: dict[str, Metric] = {}
    for m in metrics:
        name = m.name if m.name is not None else aliases.get(m.alias) if m.alias is not None else None
        if name is not None:
            out[name] = m
    return out


__all__ = [
    "ALL_METRICS",
    "BAG_METRICS",
    "BY_ALIAS",
    "BY_NAME",
    "DEVICE_METRICS",
    "NODE_METRICS",
    "BagReport",
    "Counters",
    "MetricDef",
    "bag_metrics",
    "birth_metrics",
    "changed",
    "counter_values",
    "device_birth_metrics",
    "epoch_ms",
    "resolve",
    "rig_values",
    "status_values",
]
