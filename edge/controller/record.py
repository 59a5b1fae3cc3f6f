"""One journal row as the station and `edge history` read it: a bag's sequence, its times and
acknowledgement, and, once final, its one `BagResult` (`record_from_row` decodes a row)."""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edge.errors import EdgeError
from edge.fieldbus.base import SEQUENCE_MAX
from edge.results import DIMENSIONS, BagResult, DimensionQuality, Evidence, Quality, ReasonCode, ResultStatus


class JournalError(EdgeError, RuntimeError):
    """The journal file cannot be opened or written, or a rule was about to be broken."""


#: Per dimension, how it is known (schema 2): the `Evidence` slug and the 1-sigma uncertainty in mm,
#: both NULL when the result carries no quality.  One list, for the new table and the migration.
QUALITY_COLUMNS: tuple[tuple[str, str], ...] = tuple(
    col
    for d in DIMENSIONS
    for col in (
        (f"{d}_evidence", "TEXT"),
        (f"{d}_uncertainty_mm", f"REAL CHECK ({d}_uncertainty_mm IS NULL OR {d}_uncertainty_mm >= 0)"),
    )
)


#: Schema 4: the PLC's tracking ID for the bag, and whether the clock was synced when it was stamped.
TRACE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("tracking_id", "INTEGER CHECK (tracking_id IS NULL OR tracking_id BETWEEN 0 AND 4294967295)"),
    ("clock_synced", "INTEGER CHECK (clock_synced IS NULL OR clock_synced IN (0, 1))"),
)


def wire_sequence(sequence: int) -> int:
    """The journal sequence as the uint16 register carries it: 1..65535, never 0."""
    if sequence < 1:
        raise ValueError(f"journal sequence {sequence} must be >= 1")
    return (sequence - 1) % SEQUENCE_MAX + 1


@dataclass(frozen=True)
class Record:
    """One journal row.  The result's parts read as the row's columns do (``status``, ``reason``:
    their slugs; all None while the bag is pending)."""

    sequence: int
    arrived_at: str
    source: str = ""
    finished_at: str | None = None
    published_at: str | None = None
    acked_at: str | None = None
    forwarded_at: str | None = None  # when the MQTT broker took it (Sparkplug store-and-forward)
    result: BagResult | None = None  # None while the bag's cycle runs
    tracking_id: int = 0  # the PLC's own ID for the bag (0: none sent, or journalled before schema 4)
    clock_synced: bool | None = None  # was the clock synced when finished_at was stamped (None: unknown)

    @property
    def final(self) -> bool:
        return self.result is not None

    @property
    def acked(self) -> bool:
        return self.acked_at is not None

    @property
    def wire_sequence(self) -> int:
        return wire_sequence(self.sequence)

    @property
    def status(self) -> ResultStatus | None:
        return self.result.status if self.result else None

    @property
    def reason(self) -> str | None:
        """The reason's slug; None for an ok or pending bag."""
        r = self.result.reason if self.result else ReasonCode.NONE
        return None if r is ReasonCode.NONE else r.slug

    @property
    def message(self) -> str | None:
        return self.result.message if self.result else None

    @property
    def length_mm(self) -> float | None:
        return self.result.length_mm if self.result else None

    @property
    def width_mm(self) -> float | None:
        return self.result.width_mm if self.result else None

    @property
    def height_mm(self) -> float | None:
        return self.result.height_mm if self.result else None

    @property
    def volume_l(self) -> float | None:
        return self.result.volume_l if self.result else None

    @property
    def cycle_time_ms(self) -> int | None:
        return self.result.cycle_time_ms if self.result else None

    @property
    def capture_id(self) -> str | None:
        return self.result.capture_id if self.result else None

    @property
    def quality(self) -> Quality | None:
        """Evidence and 1-sigma uncertainty per dimension, when measured."""
        return self.result.quality if self.result else None

    def as_json(self) -> dict[str, Any]:
        """The keys `edge history --json` prints."""
        return {
            "sequence": self.sequence,
            "wire_sequence": self.wire_sequence,
            "status": self.status.slug if self.status else "pending",
            "reason": self.reason,
            "message": self.message or None,
            "length_mm": self.length_mm,
            "width_mm": self.width_mm,
            "height_mm": self.height_mm,
            "volume_l": self.volume_l,
            "cycle_time_ms": self.cycle_time_ms,
            "arrived_at": self.arrived_at,
            "finished_at": self.finished_at,
            "published_at": self.published_at,
            "acked": self.acked,
            "acked_at": self.acked_at,
            "forwarded_at": self.forwarded_at,
            "source": self.source,
            "capture_id": self.capture_id,
            "tracking_id": self.tracking_id,
            "clock_synced": self.clock_synced,
            **_quality_json(self.quality),
        }

    def as_row(self) -> dict[str, Any]:
        """The flat row of `edge history --csv` (keys `HISTORY_KEYS`): `as_json` with the ``evidence``
        and ``uncertainty_mm`` objects spread into one column per dimension (``length_evidence``...)."""
        row: dict[str, Any] = {}
        for key, value in self.as_json().items():
            if key in _QUALITY_KEYS:
                row.update({f"{d}_{key}": None if value is None else value[d] for d in DIMENSIONS})
            else:
                row[key] = value
        return row


_QUALITY_KEYS = ("evidence", "uncertainty_mm")  # the keys of `Quality.as_json`


def _quality_json(quality: Quality | None) -> dict[str, Any]:
    return quality.as_json() if quality is not None else dict.fromkeys(_QUALITY_KEYS)


HISTORY_KEYS = (
    "sequence",
    "wire_sequence",
    "status",
    "reason",
    "message",
    "length_mm",
    "width_mm",
    "height_mm",
    "volume_l",
    "cycle_time_ms",
    "arrived_at",
    "finished_at",
    "published_at",
    "acked",
    "acked_at",
    "forwarded_at",
    "source",
    "capture_id",
    "tracking_id",
    "clock_synced",
    *(f"{d}_{key}" for key in _QUALITY_KEYS for d in DIMENSIONS),
)
"""The keys of `Record.as_row`, in order: the CSV columns of `edge history --csv` (those of
`Record.as_json`, with its ``evidence`` and ``uncertainty_mm`` objects one column per dimension)."""


def _quality(row: sqlite3.Row, path: Path) -> Quality | None:
    """The row's quality: None when its quality columns are all NULL; a `JournalError` naming the
    sequence when they are half filled or hold values no release writes."""
    values = {name: row[name] for name, _ in QUALITY_COLUMNS}
    if all(v is None for v in values.values()):
        return None
    seq = row["sequence"]
    missing = [name for name, v in values.items() if v is None]
    if missing:
        raise JournalError(f"{path}: sequence {seq} has a partial quality ({', '.join(missing)} empty)")
    parts = []
    for d in DIMENSIONS:
        evidence, sigma = values[f"{d}_evidence"], values[f"{d}_uncertainty_mm"]
        try:
            parts.append(DimensionQuality(Evidence.from_slug(str(evidence)), float(sigma)))
        except (ValueError, TypeError) as exc:
            raise JournalError(f"{path}: sequence {seq} has a bad {d} quality: {exc}") from None
    return Quality(*parts)


def record_from_row(row: sqlite3.Row, path: Path) -> Record:
    return Record(
        sequence=int(row["sequence"]),
        arrived_at=row["arrived_at"],
        source=row["source"],
        finished_at=row["finished_at"],
        published_at=row["published_at"],
        acked_at=row["acked_at"],
        forwarded_at=row["forwarded_at"],
        result=_result(row, path) if row["final"] else None,
        tracking_id=int(row["tracking_id"] or 0),
        clock_synced=None if row["clock_synced"] is None else bool(row["clock_synced"]),
    )


def _result(row: sqlite3.Row, path: Path) -> BagResult:
    """A final row's result; a `JournalError` naming the sequence if it holds one no release writes."""
    quality = _quality(row, path)
    try:
        return BagResult(
            ResultStatus.from_slug(str(row["status"])),
            ReasonCode.from_slug(row["reason"]) if row["reason"] else ReasonCode.NONE,
            row["message"] or "",
            length_mm=row["length_mm"],
            width_mm=row["width_mm"],
            height_mm=row["height_mm"],
            volume_l=row["volume_l"],
            cycle_time_ms=row["cycle_time_ms"],
            capture_id=row["capture_id"],
            quality=quality,
        )
    except ValueError as exc:
        raise JournalError(f"{path}: sequence {row['sequence']} has a bad result: {exc}") from None
