"""The journal's SQLite schema, and the migrations that bring an older journal up to it
(`edge.controller.journal`)."""

from __future__ import annotations

from edge.controller.record import QUALITY_COLUMNS, TRACE_COLUMNS

SCHEMA_VERSION = 4

SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS results (
    sequence      INTEGER PRIMARY KEY AUTOINCREMENT,
    arrived_at    TEXT NOT NULL,
    source        TEXT NOT NULL DEFAULT '',
    final         INTEGER NOT NULL DEFAULT 0 CHECK (final IN (0, 1)),
    finished_at   TEXT,
    status        TEXT CHECK (status IS NULL OR status IN ('ok', 'rejected', 'failed')),
    reason        TEXT,
    message       TEXT,
    length_mm     REAL,
    width_mm      REAL,
    height_mm     REAL,
    volume_l      REAL,
    cycle_time_ms INTEGER,
    capture_id    TEXT,
    published_at  TEXT,
    acked_at      TEXT,
    {", ".join(f"{name} {decl}" for name, decl in QUALITY_COLUMNS)},
    forwarded_at  TEXT,
    {", ".join(f"{name} {decl}" for name, decl in TRACE_COLUMNS)}
);
CREATE INDEX IF NOT EXISTS results_unacked ON results (sequence) WHERE acked_at IS NULL;
"""

#: Made after `_migrate`, which adds the column a schema-2 file lacks.
INDEXES = (
    "CREATE INDEX IF NOT EXISTS results_unforwarded ON results (sequence) "
    "WHERE final = 1 AND forwarded_at IS NULL",
)

#: The statements that take a journal from schema N to N + 1, run in order in the transaction that
#: opens it.  A migration only adds (columns default to NULL): rows and sequences stay as they were.
MIGRATIONS: dict[int, tuple[str, ...]] = {
    1: tuple(f"ALTER TABLE results ADD COLUMN {name} {decl}" for name, decl in QUALITY_COLUMNS),
    # Results journalled before the edge node existed have not been forwarded: it sends them too.
    2: ("ALTER TABLE results ADD COLUMN forwarded_at TEXT",),
    # Older rows keep NULL: no tracking ID was sent, and whether the clock was synced is not known.
    3: tuple(f"ALTER TABLE results ADD COLUMN {name} {decl}" for name, decl in TRACE_COLUMNS),
}
