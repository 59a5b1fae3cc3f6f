"""HistoryRead (raw) of the dimensions, volume, status and reason, served from the result journal.

The journal (`edge.controller.journal`) already holds every final result with its time; the
server keeps no history of its own.  Each read opens its own read-only SQLite connection in a
worker thread (``mode=ro``: it cannot write, and it never waits on the journal's thread or holds
the event loop), selects the final rows whose ``finished_at`` falls in the requested range, and
answers each as a DataValue whose SourceTimestamp is the bag's finish time.  A dimension a bag
has not (a rejection, a failure) is left out of that dimension's history.
"""

from __future__ import annotations

import asyncio
import sqlite3
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from asyncua import ua
from asyncua.server.history import HistoryStorageInterface

from edge.fieldbus.opcua_build import nid, ua_time
from edge.fieldbus.opcua_model import BY_KEY
from edge.log import get_logger
from edge.results import ReasonCode, ResultStatus

log = get_logger("fieldbus.opcua")

#: The journal column behind each historized node, and how a cell becomes the node's value.
COLUMNS: dict[str, tuple[str, Callable[[Any], Any], ua.VariantType]] = {
    "Measurement.Length": ("length_mm", float, ua.VariantType.Double),
    "Measurement.Width": ("width_mm", float, ua.VariantType.Double),
    "Measurement.Height": ("height_mm", float, ua.VariantType.Double),
    "Measurement.Volume": ("volume_l", float, ua.VariantType.Double),
    "Measurement.Status": ("status", lambda s: ResultStatus.from_slug(s).code, ua.VariantType.UInt32),
    "Measurement.ReasonCode": (
        "reason",
        lambda s: int(ReasonCode.from_slug(s)) if s else 0,
        ua.VariantType.UInt32,
    ),
}
assert {k for k, n in BY_KEY.items() if n.historized} == set(COLUMNS), "the model's historized nodes"

MAX_VALUES = 10000  # per request, when the client asks for all


def _bound(t: datetime | None) -> datetime | None:
    """A request time as a UTC datetime; None (or OPC UA's null time) for an open end."""
    if t is None or t.year <= 1601:
        return None
    return t if t.tzinfo else t.replace(tzinfo=UTC)


def read_rows(
    path: Path, column: str, start: datetime | None, end: datetime | None, limit: int
) -> list[tuple[str, Any]]:
    """(finished_at, value) of final rows in [start, end] that have ``column``, oldest first
    (newest first when ``end`` is before ``start``, as Part 11 asks); ``limit`` + 1 at most."""
    if column not in {c for c, _, _ in COLUMNS.values()}:
        raise ValueError(f"journal column {column!r} is not historized")
    backwards = start is not None and end is not None and end < start
    low, high = (end, start) if backwards else (start, end)
    # An ok bag's reason is NULL (none, 0); a bag without a dimension has no value in its history.
    where, args = ["final = 1"] if column == "reason" else ["final = 1", f"{column} IS NOT NULL"], []
    if low is not None:
        where.append("finished_at >= ?")
        args.append(low.astimezone(UTC).isoformat(timespec="milliseconds"))
    if high is not None:
        where.append("finished_at <= ?")
        args.append(high.astimezone(UTC).isoformat(timespec="milliseconds"))
    order = "DESC" if backwards else "ASC"
    sql = (
        f"SELECT finished_at, {column} FROM results WHERE {' AND '.join(where)} "
        f"ORDER BY finished_at {order}, sequence {order} LIMIT ?"
    )
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
    try:
        return [(str(t), v) for t, v in db.execute(sql, (*args, limit + 1))]
    finally:
        db.close()


class JournalHistory(HistoryStorageInterface):
    """asyncua's history storage, read from the journal; the station's values are not stored twice."""

    def __init__(self, journal_path: Path, model_ns: int) -> None:
        super().__init__(max_history_data_response_size=MAX_VALUES)
        self.journal_path = journal_path
        self._by_node = {nid(key, model_ns): key for key in COLUMNS}

    async def init(self) -> None:
        return None

    async def new_historized_node(self, node_id: ua.NodeId, period: timedelta | None, count: int = 0) -> None:
        return None

    async def save_node_value(self, node_id: ua.NodeId, datavalue: ua.DataValue) -> None:
        return None  # the journal is the history

    async def read_node_history(
        self, node_id: ua.NodeId, start: datetime | None, end: datetime | None, nb_values: int
    ) -> tuple[list[ua.DataValue], datetime | None]:
        key = self._by_node.get(node_id)
        if key is None:
            return [], None
        column, convert, vtype = COLUMNS[key]
        limit = nb_values if 0 < nb_values <= MAX_VALUES else MAX_VALUES
        try:
            rows = await asyncio.to_thread(
                read_rows, self.journal_path, column, _bound(start), _bound(end), limit
            )
        except sqlite3.Error as exc:
            log.warning("opcua_history_unreadable", journal=str(self.journal_path), error=str(exc))
            return [], None
        more = rows[limit:]
        values = [
            ua.DataValue(
                ua.Variant(convert(v), vtype),
                SourceTimestamp=(t := ua_time(datetime.fromisoformat(ts))),
                ServerTimestamp=t,
            )
            for ts, v in rows[:limit]
        ]
        cont = datetime.fromisoformat(more[0][0]) if more else None
        return values, cont

    async def stop(self) -> None:
        return None
