"""A bag's result as the fleet host reads it: `FleetBag`, its columns, and its decoding from metrics.

`bag_from_metrics` turns the ``Bag/...`` metrics of one NDATA (by name, `edge.fleet.metrics`)
into a `FleetBag`, or raises `BadBag` naming the metric that is missing or of the wrong type.  It
is pure: the state machine (`edge.fleet.host`) gives it what it knows of the node (its birth's
journal and ``bdSeq``) and counts the bag.  `RESULT_FIELDS` are what every copy of a bag must agree
on, `BAG_COLUMNS` the record's CSV columns, and `PUBLISHED_ALIASES` the station's node aliases a
bag is read with when the host has not seen the node's birth.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime

from edge.fleet import metrics as m
from edge.fleet.payload import Metric, Value

_MAX_INT64 = (1 << 63) - 1  # SQLite's INTEGER: larger sequences are refused, not wrapped


def iso_ms(epoch_ms: int) -> str:
    """Epoch milliseconds as ISO 8601 UTC with milliseconds."""
    return datetime.fromtimestamp(epoch_ms / 1000, UTC).isoformat(timespec="milliseconds")


@dataclass(frozen=True)
class FleetBag:
    """One bag's result as a station published it, and when and how the host received it."""

    group_id: str
    edge_node_id: str
    journal: str  # the station journal's id: with the sequence, names the bag for good
    sequence: int
    status: str  # ok, rejected or failed
    reason: str  # empty when ok
    length_mm: float | None
    width_mm: float | None
    height_mm: float | None
    volume_l: float | None
    length_uncertainty_mm: float | None
    width_uncertainty_mm: float | None
    height_uncertainty_mm: float | None
    cycle_time_ms: int | None
    finished_at_ms: int  # epoch ms: when the result became final in the station's journal
    received_ms: int  # epoch ms: when the host received this copy
    historical: bool  # sent from the station's store-and-forward, not live
    bd_seq: int | None  # the birth it came in

    @property
    def key(self) -> tuple[str, str, str, int]:
        return (self.group_id, self.edge_node_id, self.journal, self.sequence)

    def result(self) -> tuple[object, ...]:
        """What every copy of the bag must agree on (`RESULT_FIELDS`)."""
        return tuple(getattr(self, f) for f in RESULT_FIELDS)

    def as_json(self) -> dict[str, str | int | float | bool | None]:
        """The bag as one flat object (the CSV columns, `BAG_COLUMNS`, in order)."""
        return {
            "group_id": self.group_id,
            "edge_node_id": self.edge_node_id,
            "journal": self.journal,
            "sequence": self.sequence,
            "status": self.status,
            "reason": self.reason,
            "length_mm": self.length_mm,
            "width_mm": self.width_mm,
            "height_mm": self.height_mm,
            "volume_l": self.volume_l,
            "length_uncertainty_mm": self.length_uncertainty_mm,
            "width_uncertainty_mm": self.width_uncertainty_mm,
            "height_uncertainty_mm": self.height_uncertainty_mm,
            "cycle_time_ms": self.cycle_time_ms,
            "finished_at": iso_ms(self.finished_at_ms),
            "finished_at_ms": self.finished_at_ms,
            "received_ms": self.received_ms,
            "historical": self.historical,
            "bd_seq": self.bd_seq,
        }


#: The result of a bag: status, reason, dimensions and their uncertainties.
RESULT_FIELDS: tuple[str, ...] = (
    "status",
    "reason",
    "length_mm",
    "width_mm",
    "height_mm",
    "volume_l",
    "length_uncertainty_mm",
    "width_uncertainty_mm",
    "height_uncertainty_mm",
)

BAG_COLUMNS: tuple[str, ...] = (
    "group_id",
    "edge_node_id",
    "journal",
    "sequence",
    *RESULT_FIELDS,
    "cycle_time_ms",
    "finished_at",
    "finished_at_ms",
    "received_ms",
    "historical",
    "bd_seq",
)

#: The station's node aliases (`edge.fleet.metrics`: published, never reused).  A bag from a node whose
#: birth this host has not seen (queued for it by the broker while it was away, or sent after a birth
#: it missed) is read with these; everything else waits for the rebirth the host asks for.
PUBLISHED_ALIASES: Mapping[int, str] = {d.alias: d.name for d in m.NODE_METRICS}


class BadBag(ValueError):
    """A bag message whose metrics do not make a bag (the message names the metric)."""


# -- decoding ---------------------------------------------------------------------------------------


def _int(v: Value, what: str, *, optional: bool = False) -> int | None:
    if v is None and optional:
        return None
    if not isinstance(v, int) or isinstance(v, bool):
        raise BadBag(f"{what} is {v!r}, not an integer")
    return v


def _float(v: Value, what: str) -> float | None:
    if v is None:
        return None
    if not isinstance(v, int | float) or isinstance(v, bool):
        raise BadBag(f"{what} is {v!r}, not a number")
    return float(v)


def _str(v: Value, what: str) -> str:
    if not isinstance(v, str):
        raise BadBag(f"{what} is {v!r}, not a string")
    return v


def _value(named: Mapping[str, Metric], d: m.MetricDef) -> Value:
    x = named.get(d.name)
    return None if x is None else x.value


def _sequence(named: Mapping[str, Metric]) -> int:
    sequence = _int(_value(named, m.BAG_SEQUENCE), "Bag/Sequence")
    assert sequence is not None
    if not 0 <= sequence <= _MAX_INT64:
        raise BadBag(f"Bag/Sequence {sequence} is out of range")
    return sequence


def _journal(named: Mapping[str, Metric], birth_journal: Value) -> str:
    journal = _value(named, m.BAG_JOURNAL)
    if journal is None:
        journal = birth_journal  # the birth's Properties/Journal
    journal = _str(journal, "Bag/Journal")
    if not journal:
        raise BadBag("Bag/Journal is empty")
    return journal


def bag_from_metrics(
    named: Mapping[str, Metric],
    *,
    group_id: str,
    edge_node_id: str,
    birth_journal: Value,
    bd_seq: int | None,
    payload_timestamp_ms: int,
    received_ms: int,
) -> FleetBag:
    """The bag in one NDATA's metrics (by name; ``Bag/Sequence`` among them), or `BadBag`.

    ``Bag/Journal`` defaults to ``birth_journal`` (the node birth's ``Properties/Journal``) and
    ``Bag/Finished At`` to the timestamp of ``Bag/Sequence``, then to the payload's."""
    seq_metric = named[m.BAG_SEQUENCE.name]
    sequence = _sequence(named)
    journal = _journal(named, birth_journal)
    status = _str(_value(named, m.BAG_STATUS), "Bag/Status")
    reason = _value(named, m.BAG_REASON)
    finished = _value(named, m.BAG_FINISHED)
    if finished is None:
        finished = seq_metric.timestamp_ms if seq_metric.timestamp_ms is not None else payload_timestamp_ms
    return FleetBag(
        group_id=group_id,
        edge_node_id=edge_node_id,
        journal=journal,
        sequence=sequence,
        status=status,
        reason="" if reason is None else _str(reason, "Bag/Reason"),
        length_mm=_float(_value(named, m.BAG_LENGTH), "Bag/Length"),
        width_mm=_float(_value(named, m.BAG_WIDTH), "Bag/Width"),
        height_mm=_float(_value(named, m.BAG_HEIGHT), "Bag/Height"),
        volume_l=_float(_value(named, m.BAG_VOLUME), "Bag/Volume"),
        length_uncertainty_mm=_float(_value(named, m.BAG_LENGTH_SIGMA), "Bag/Length Uncertainty"),
        width_uncertainty_mm=_float(_value(named, m.BAG_WIDTH_SIGMA), "Bag/Width Uncertainty"),
        height_uncertainty_mm=_float(_value(named, m.BAG_HEIGHT_SIGMA), "Bag/Height Uncertainty"),
        cycle_time_ms=_int(_value(named, m.BAG_CYCLE), "Bag/Cycle Time", optional=True),
        finished_at_ms=_int(finished, "Bag/Finished At") or 0,
        received_ms=received_ms,
        historical=seq_metric.is_historical,
        bd_seq=bd_seq,
    )


__all__ = [
    "BAG_COLUMNS",
    "PUBLISHED_ALIASES",
    "RESULT_FIELDS",
    "BadBag",
    "FleetBag",
    "bag_from_metrics",
    "iso_ms",
]
