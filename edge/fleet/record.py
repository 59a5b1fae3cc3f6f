"""The fleet record: every bag the primary host received, once, in SQLite.

A bag is named by (group, edge node, journal, sequence): the station's journal id and sequence
never repeat, so the same bag coming again (a QoS 1 redelivery, the node's re-send at every birth, a
replay after a reconnect) is the same row.  The first copy is kept; a copy whose result differs is a
warning (``fleet_duplicate_differs``), because a station never changes a final result.

Like the station journal (`edge.controller.journal`): WAL with ``synchronous=FULL``, so a bag the
host has acknowledged to the broker is on disk; a ``meta`` table holds the schema version; a file
that is not a fleet record (corrupt, another database, a newer schema) is refused with a
`FleetRecordError` naming it, never rewritten.  `FleetRecord` is synchronous and used from one
thread at a time (`edge.fleet.watch` gives it a thread of its own).
"""

from __future__ import annotations

import contextlib
import csv
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from edge.errors import EdgeError
from edge.fleet.bags import BAG_COLUMNS, RESULT_FIELDS, FleetBag
from edge.log import get_logger
from edge.storage import open_durable, transaction

log = get_logger("fleet.record")

SCHEMA_VERSION = 1
KIND = "edge-fleet-record"

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE bags (
    group_id              TEXT NOT NULL,
    edge_node_id          TEXT NOT NULL,
    journal               TEXT NOT NULL,
    sequence              INTEGER NOT NULL CHECK (sequence >= 0),
    status                TEXT NOT NULL,
    reason                TEXT NOT NULL DEFAULT '',
    length_mm             REAL,
    width_mm              REAL,
    height_mm             REAL,
    volume_l              REAL,
    length_uncertainty_mm REAL,
    width_uncertainty_mm  REAL,
    height_uncertainty_mm REAL,
    cycle_time_ms         INTEGER,
    finished_at_ms        INTEGER NOT NULL,
    received_ms           INTEGER NOT NULL,
    historical            INTEGER NOT NULL CHECK (historical IN (0, 1)),
    bd_seq                INTEGER,
    PRIMARY KEY (group_id, edge_node_id, journal, sequence)
) WITHOUT ROWID;
"""

#: The row's columns, in `FleetBag` field order.
_FIELDS: tuple[str, ...] = tuple(FleetBag.__dataclass_fields__)
_INSERT = f"INSERT OR IGNORE INTO bags ({', '.join(_FIELDS)}) VALUES ({', '.join('?' * len(_FIELDS))})"
_KEY = "group_id=? AND edge_node_id=? AND journal=? AND sequence=?"


class FleetRecordError(EdgeError, RuntimeError):
    """The fleet record file cannot be opened, read or written."""


@dataclass(frozen=True)
class NodeSummary:
    """What the record holds for one node (`edge fleet status`)."""

    group_id: str
    edge_node_id: str
    bags: int
    ok: int
    rejected: int
    failed: int
    historical: int
    journals: int
    first_finished_ms: int
    last_finished_ms: int
    last_received_ms: int


class FleetRecord:
    """The synchronous record; use from one thread at a time."""

    def __init__(self, path: str | Path, *, create: bool = True) -> None:
        """Open the record at ``path``, creating it (and its directory) if ``create``; otherwise a
        missing file is a `FleetRecordError`."""
        self.path = Path(path)
        self.duplicates = 0  # copies of recorded bags seen since this record was opened
        self.differing = 0  # ... of which with another result than the recorded one
        if not create and not self.path.is_file():
            raise FleetRecordError(f"{self.path}: no fleet record here (is --db right?)")
        self._db = open_durable(self.path, FleetRecordError, "fleet record", create=create)
        try:
            with self._tx():
                self._check_or_create()
            self._db.execute("PRAGMA quick_check").fetchone()
        except sqlite3.DatabaseError as exc:
            self._db.close()
            raise FleetRecordError(f"{self.path}: not a usable fleet record ({exc})") from None
        except BaseException:
            self._db.close()
            raise

    def __repr__(self) -> str:
        return f"<FleetRecord {self.path}>"

    def _check_or_create(self) -> None:
        """Create the tables in an empty file; in any other, insist on our kind and schema."""
        tables = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not tables:
            for stmt in _SCHEMA.strip().split(";"):
                if stmt.strip():
                    self._db.execute(stmt)
            self._db.executemany(
                "INSERT INTO meta VALUES (?, ?)", [("kind", KIND), ("schema", str(SCHEMA_VERSION))]
            )
            return
        meta = {}
        if "meta" in tables:
            meta = {str(k): str(v) for k, v in self._db.execute("SELECT key, value FROM meta")}
        if meta.get("kind") != KIND or "bags" not in tables:
            found = ", ".join(sorted(tables))
            raise FleetRecordError(f"{self.path}: not a fleet record (it holds the tables {found})")
        if meta.get("schema") != str(SCHEMA_VERSION):
            raise FleetRecordError(
                f"{self.path}: fleet record schema {meta.get('schema')} is not the supported {SCHEMA_VERSION}"
            )

    def _tx(self) -> contextlib.AbstractContextManager[None]:
        return transaction(self._db)

    @contextlib.contextmanager
    def _sql(self, what: str) -> Iterator[None]:
        try:
            yield
        except sqlite3.Error as exc:
            raise FleetRecordError(f"{self.path}: cannot {what} ({exc})") from None

    def close(self) -> None:
        with contextlib.suppress(sqlite3.Error):
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        self._db.close()

    def __enter__(self) -> FleetRecord:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- writes -------------------------------------------------------------------------------------

    def add(self, bag: FleetBag) -> bool:
        """Record ``bag``, committed; False if it was already recorded (the first copy is kept)."""
        values = [getattr(bag, f) for f in _FIELDS]
        what = f"record bag {bag.journal}/{bag.sequence} of {bag.group_id}/{bag.edge_node_id}"
        with self._sql(what), self._tx():
            if self._db.execute(_INSERT, values).rowcount == 1:
                return True
            kept = self._db.execute(f"SELECT * FROM bags WHERE {_KEY}", bag.key).fetchone()
        self.duplicates += 1
        first = _bag(kept, self.path)
        fields = {
            "group_id": bag.group_id,
            "edge_node_id": bag.edge_node_id,
            "journal": bag.journal,
            "sequence": bag.sequence,
            "historical": bag.historical,
        }
        if first.result() != bag.result():
            self.differing += 1
            recorded = dict(zip(RESULT_FIELDS, first.result(), strict=True))
            received = dict(zip(RESULT_FIELDS, bag.result(), strict=True))
            log.warning("fleet_duplicate_differs", **fields, recorded=recorded, received=received)
        else:
            log.info("fleet_duplicate", **fields)
        return False

    # -- reads --------------------------------------------------------------------------------------

    def bags(self, group: str | None = None, node: str | None = None) -> list[FleetBag]:
        """The recorded bags (of one group, or one node), by group, node, journal and sequence."""
        where, args = [], []
        if group is not None:
            where.append("group_id=?")
            args.append(group)
        if node is not None:
            where.append("edge_node_id=?")
            args.append(node)
        sql = "SELECT * FROM bags"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY group_id, edge_node_id, journal, sequence"
        with self._sql("read the bags"):
            rows = self._db.execute(sql, args).fetchall()
        return [_bag(r, self.path) for r in rows]

    def count(self) -> int:
        with self._sql("count the bags"):
            return int(self._db.execute("SELECT count(*) FROM bags").fetchone()[0])

    def summary(self) -> list[NodeSummary]:
        """Per node: how many bags, of which status, over which time."""
        sql = """
            SELECT group_id, edge_node_id, count(*),
                   sum(status = 'ok'), sum(status = 'rejected'), sum(status = 'failed'), sum(historical),
                   count(DISTINCT journal), min(finished_at_ms), max(finished_at_ms), max(received_ms)
            FROM bags GROUP BY group_id, edge_node_id ORDER BY group_id, edge_node_id
        """
        with self._sql("summarise the bags"):
            rows = self._db.execute(sql).fetchall()
        return [NodeSummary(str(r[0]), str(r[1]), *(int(v) for v in tuple(r)[2:])) for r in rows]

    def export_csv(self, stream: TextIO, group: str | None = None, node: str | None = None) -> int:
        """Write the bags as CSV with a header row (`BAG_COLUMNS`); returns the number of bags."""
        w = csv.DictWriter(stream, fieldnames=list(BAG_COLUMNS), lineterminator="\n")
        w.writeheader()
        bags = self.bags(group, node)
        for bag in bags:
            row = bag.as_json()
            row["historical"] = int(bool(row["historical"]))
            w.writerow(row)
        return len(bags)


def _bag(row: sqlite3.Row, path: Path) -> FleetBag:
    try:
        values = {f: row[f] for f in _FIELDS}
        values["historical"] = bool(values["historical"])
        return FleetBag(**values)
    except (IndexError, TypeError) as exc:
        raise FleetRecordError(f"{path}: a bag row cannot be read ({exc})") from None


__all__ = ["KIND", "SCHEMA_VERSION", "FleetRecord", "FleetRecordError", "NodeSummary"]
