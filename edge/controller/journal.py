"""The result journal: SQLite in the state directory, so no bag's result is lost or duplicated.

Rules (each one a test in tests/controller/test_journal.py):

* A bag gets its row, and its sequence number, the moment it arrives (`record_arrival`); the row is
  made final exactly once (`finalise`), as ok, rejected or failed with a reason.  A row still
  pending when the station starts again is finalised as failed (``aborted``: the station stopped
  during that bag's cycle), so every bag that arrived ends with exactly one final record.
* Sequence numbers come from an AUTOINCREMENT key: they only grow, also across restarts and even
  if rows were deleted.  The PLC sees them modulo 65535 (`wire_sequence`; 0 means "no result").
  The last one given out is also kept beside the journal (`edge.controller.sequence_mark`): an
  emptied or deleted journal is refused at open, a new one continues the sequence
  (`edge journal init`), and a restored older copy continues after the mark.
* A result is final in the journal (committed with ``synchronous=FULL``) before it is published;
  results not yet acknowledged are published again, oldest first, after a restart.
* Each result records when the MQTT broker took it (``forwarded_at``, schema 3), for the
  Sparkplug edge node's store-and-forward (`edge.fleet`): results the broker has not had are
  forwarded, oldest first, whenever it can take them; the journal's ``journal_id`` (made once, kept
  in ``meta``) says with the sequence which bag a fleet record holds, and ``sparkplug_bd_seq`` keeps
  the edge node's birth/death sequence across restarts.
* A bag may carry the PLC's own tracking ID (``tracking_id``, schema 4, 0 when the PLC sent none),
  recorded with its arrival; a final record says whether the wall clock was NTP-synchronised when
  it was stamped (``clock_synced``, schema 4: 1 or 0; NULL for rows an older release wrote).
* A journal written by an older release is migrated in place when it is opened (`MIGRATIONS`, in
  the same transaction that checks the schema), so an upgraded station keeps its history and its
  sequence numbers; a journal from a newer release is refused, never rewritten.

The database runs in one worker thread (sqlite3 objects stay on the thread that made them); the
async `Journal` is the station's handle, `JournalDb` the synchronous core the CLI also reads.  The
event loop never queries the database (a read waits on the connection's lock behind a commit's
fsync): what it needs at once, `Journal.id`, is read on the journal's thread when it opens.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import sqlite3
import uuid
from collections.abc import Callable, Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

from edge.clock import ClockSync, system_clock_sync
from edge.controller.journal_schema import INDEXES, MIGRATIONS, SCHEMA, SCHEMA_VERSION
from edge.controller.record import (
    HISTORY_KEYS,
    QUALITY_COLUMNS,
    JournalError,
    Record,
    record_from_row,
    wire_sequence,
)
from edge.controller.sequence_mark import SequenceMark, check_not_lost, note_sequence, read_mark
from edge.fieldbus.base import check_tracking_id
from edge.log import get_logger
from edge.results import BagResult, Quality, ReasonCode, ResultStatus
from edge.storage import open_durable, transaction

_T = TypeVar("_T")

log = get_logger("journal")

_SET_QUALITY = ", ".join(f"{name}=?" for name, _ in QUALITY_COLUMNS)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


class JournalDb:
    """The synchronous journal; use from one thread at a time."""

    def __init__(
        self,
        path: str | Path,
        clock_sync: ClockSync | None = None,
        *,
        new: bool = False,
        continue_from: int = 0,
    ) -> None:
        """Open the journal at ``path``, creating it when there is none yet.

        A journal that was lost (an empty file, or none beside its sequence mark) is refused unless
        ``new`` (`edge journal init`); sequences then continue after the mark's, or after
        ``continue_from`` if that is higher (`edge.controller.sequence_mark`)."""
        self.path = Path(path)
        self._clock_sync = clock_sync if clock_sync is not None else system_clock_sync()
        mark = read_mark(self.path) if new else check_not_lost(self.path)
        self._db = open_durable(self.path, JournalError, "journal", kind="journal database")
        try:
            with self._tx():
                # On an existing file the tables keep their columns; `_migrate` adds what is missing.
                for stmt in SCHEMA.strip().split(";"):
                    if stmt.strip():
                        self._db.execute(stmt)
                row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
                if row is None:
                    self._db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
                else:
                    self._migrate(row[0])
                for stmt in INDEXES:
                    self._db.execute(stmt)
                self._db.execute(
                    "INSERT OR IGNORE INTO meta VALUES ('journal_id', ?)", (uuid.uuid4().hex[:16],)
                )
            self._db.execute("PRAGMA quick_check").fetchone()
            self._id = self.journal_id
            self._continue_after(max(mark.last_sequence if mark else 0, continue_from), expected=new)
        except sqlite3.DatabaseError as exc:
            self._db.close()
            raise JournalError(f"{self.path}: not a usable journal database ({exc})") from None
        except BaseException:
            self._db.close()
            raise

    def __repr__(self) -> str:
        return f"<JournalDb {self.path}>"

    def _continue_after(self, floor: int, expected: bool) -> None:
        """Let the next sequence be above ``floor`` (a sequence mark ahead of this journal: a restored
        copy, or a journal started anew), so that no sequence is given out twice."""
        last = self.last_sequence()
        if floor <= last:
            return
        with self._tx():
            self._db.execute("DELETE FROM sqlite_sequence WHERE name='results'")
            self._db.execute("INSERT INTO sqlite_sequence (name, seq) VALUES ('results', ?)", (floor,))
        (log.info if expected else log.warning)(
            "journal_sequence_advanced", path=str(self.path), last_in_journal=last, next_sequence=floor + 1
        )

    def _migrate(self, found: str) -> None:
        """Bring a journal of an older schema up to `SCHEMA_VERSION` (inside the opening transaction,
        so a failure leaves the file as it was); refuse one this release does not know."""
        try:
            version = int(found)
        except ValueError:
            version = 0
        if not 1 <= version <= SCHEMA_VERSION:
            raise JournalError(f"{self.path}: journal schema {found} is not the supported {SCHEMA_VERSION}")
        if version == SCHEMA_VERSION:
            return
        for v in range(version, SCHEMA_VERSION):
            for stmt in MIGRATIONS[v]:
                self._db.execute(stmt)
        self._db.execute("UPDATE meta SET value=? WHERE key='schema'", (str(SCHEMA_VERSION),))
        log.info("journal_migrated", path=str(self.path), from_schema=version, to_schema=SCHEMA_VERSION)

    def _tx(self) -> contextlib.AbstractContextManager[None]:
        return transaction(self._db)

    def close(self) -> None:
        with contextlib.suppress(sqlite3.Error):
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        self._db.close()

    # -- writes -------------------------------------------------------------------------------------

    def record_arrival(self, source: str = "", tracking_id: int = 0) -> int:
        """A bag arrived (with the PLC's tracking ID for it, 0 for none): its row and sequence number,
        committed."""
        check_tracking_id(tracking_id, "journal arrival")
        with self._write("record the arrival"), self._tx():
            cur = self._db.execute(
                "INSERT INTO results (arrived_at, source, tracking_id) VALUES (?, ?, ?)",
                (_now(), source, tracking_id),
            )
            assert cur.lastrowid is not None
            sequence = int(cur.lastrowid)
        note_sequence(
            self.path, SequenceMark(sequence, self._id)
        )  # after the commit: the journal is the record
        return sequence

    def finalise(self, sequence: int, result: BagResult) -> Record:
        """Make the bag's record final with its result; a second final record for the same bag is
        refused."""
        synced = self._synced()
        with self._write(f"finalise sequence {sequence}"), self._tx():
            cur = self._db.execute(
                "UPDATE results SET final=1, finished_at=?, status=?, reason=?, message=?, length_mm=?, "
                f"width_mm=?, height_mm=?, volume_l=?, cycle_time_ms=?, capture_id=?, {_SET_QUALITY}, "
                "clock_synced=? WHERE sequence=? AND final=0",
                (
                    _now(),
                    result.status.slug,
                    None if result.reason is ReasonCode.NONE else result.reason.slug,
                    result.message,
                    result.length_mm,
                    result.width_mm,
                    result.height_mm,
                    result.volume_l,
                    result.cycle_time_ms,
                    result.capture_id,
                    *_quality_columns(result.quality),
                    synced,
                    sequence,
                ),
            )
            if cur.rowcount != 1:
                known = self._db.execute("SELECT final FROM results WHERE sequence=?", (sequence,)).fetchone()
                why = "no such bag" if known is None else "it already has its final record"
                raise JournalError(f"journal: cannot finalise sequence {sequence}: {why}")
        rec = self.get(sequence)
        assert rec is not None
        return rec

    def _synced(self) -> int:
        """1 if the wall clock is synchronised now (the stamp about to be written holds), else 0."""
        return int(self._clock_sync.synced())

    def mark_published(self, sequence: int) -> None:
        with self._write(f"mark sequence {sequence} published"), self._tx():
            self._db.execute(
                "UPDATE results SET published_at=? WHERE sequence=? AND published_at IS NULL",
                (_now(), sequence),
            )

    def mark_acked(self, sequence: int) -> bool:
        """Record the PLC's acknowledgement; False if it was already recorded (a repeated ack)."""
        with self._write(f"mark sequence {sequence} acknowledged"), self._tx():
            cur = self._db.execute(
                "UPDATE results SET acked_at=? WHERE sequence=? AND final=1 AND acked_at IS NULL",
                (_now(), sequence),
            )
            return cur.rowcount == 1

    def mark_forwarded(self, sequences: Sequence[int]) -> int:
        """The MQTT broker took these results (store-and-forward); returns how many were new."""
        if not sequences:
            return 0
        with self._write("mark results forwarded"), self._tx():
            now = _now()
            cur = self._db.executemany(
                "UPDATE results SET forwarded_at=? WHERE sequence=? AND final=1 AND forwarded_at IS NULL",
                [(now, seq) for seq in sequences],
            )
            return int(cur.rowcount)

    def next_bd_seq(self) -> int:
        """The Sparkplug bdSeq of the next MQTT session (0..255, one up from the last, kept here so a
        restarted station never reuses the one its stale NDEATH carries)."""
        with self._write("advance the Sparkplug bdSeq"), self._tx():
            row = self._db.execute("SELECT value FROM meta WHERE key='sparkplug_bd_seq'").fetchone()
            nxt = 0 if row is None else (int(row[0]) + 1) % 256
            self._db.execute("INSERT OR REPLACE INTO meta VALUES ('sparkplug_bd_seq', ?)", (str(nxt),))
            return nxt

    def recover(self) -> list[int]:
        """At start-up: finalise bags whose cycle was cut short; returns their sequences."""
        with self._write("recover unfinished bags"), self._tx():
            rows = self._db.execute("SELECT sequence FROM results WHERE final=0 ORDER BY sequence").fetchall()
            for (seq,) in rows:
                self._db.execute(
                    "UPDATE results SET final=1, finished_at=?, status=?, reason=?, message=?, "
                    "clock_synced=? WHERE sequence=? AND final=0",
                    (
                        _now(),
                        ResultStatus.FAILED.slug,
                        ReasonCode.ABORTED.slug,
                        "the station stopped during this bag's cycle",
                        self._synced(),
                        seq,
                    ),
                )
        return [int(r[0]) for r in rows]

    @contextlib.contextmanager
    def _write(self, what: str) -> Iterator[None]:
        try:
            yield
        except sqlite3.Error as exc:
            raise JournalError(f"{self.path}: cannot {what} ({exc})") from exc

    # -- reads --------------------------------------------------------------------------------------

    def get(self, sequence: int) -> Record | None:
        row = self._db.execute("SELECT * FROM results WHERE sequence=?", (sequence,)).fetchone()
        return None if row is None else record_from_row(row, self.path)

    @property
    def journal_id(self) -> str:
        """This journal's id, made when it was created (or first opened by schema 3)."""
        row = self._db.execute("SELECT value FROM meta WHERE key='journal_id'").fetchone()
        return str(row[0])

    def unforwarded(self, limit: int) -> list[Record]:
        """Final results the broker has not taken, oldest first (at most ``limit``)."""
        rows = self._db.execute(
            "SELECT * FROM results WHERE final=1 AND forwarded_at IS NULL ORDER BY sequence LIMIT ?",
            (limit,),
        ).fetchall()
        return [record_from_row(r, self.path) for r in rows]

    def last_forwarded(self, count: int) -> list[Record]:
        """The ``count`` newest results the broker took, oldest first (re-sent at every birth)."""
        rows = self._db.execute(
            "SELECT * FROM results WHERE final=1 AND forwarded_at IS NOT NULL ORDER BY sequence DESC LIMIT ?",
            (count,),
        ).fetchall()
        return [record_from_row(r, self.path) for r in reversed(rows)]

    def unforwarded_count(self) -> int:
        row = self._db.execute(
            "SELECT count(*) FROM results WHERE final=1 AND forwarded_at IS NULL"
        ).fetchone()
        return int(row[0])

    def unacked(self) -> list[Record]:
        """Final results the PLC has not acknowledged, oldest first (the publish queue)."""
        rows = self._db.execute(
            "SELECT * FROM results WHERE final=1 AND acked_at IS NULL ORDER BY sequence"
        ).fetchall()
        return [record_from_row(r, self.path) for r in rows]

    def history(self, since: datetime | None = None) -> list[Record]:
        try:
            if since is None:
                rows = self._db.execute("SELECT * FROM results ORDER BY sequence").fetchall()
            else:
                rows = self._db.execute(
                    "SELECT * FROM results WHERE arrived_at >= ? ORDER BY sequence",
                    (since.astimezone(UTC).isoformat(timespec="milliseconds"),),
                ).fetchall()
        except sqlite3.DatabaseError as exc:
            raise JournalError(f"{self.path}: cannot read the journal ({exc})") from None
        return [record_from_row(r, self.path) for r in rows]

    def last_sequence(self) -> int:
        row = self._db.execute("SELECT seq FROM sqlite_sequence WHERE name='results'").fetchone()
        return int(row[0]) if row is not None else 0

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(("ok", "rejected", "failed", "pending", "unacked"), 0)
        for status, final, acked, n in self._db.execute(
            "SELECT status, final, acked_at IS NOT NULL, count(*) FROM results GROUP BY 1, 2, 3"
        ):
            if not final:
                out["pending"] += n
                continue
            out[status] += n
            if not acked:
                out["unacked"] += n
        return out


def _quality_columns(quality: Quality | None) -> list[str | float | None]:
    """The `QUALITY_COLUMNS` values for a quality (all NULL for none)."""
    if quality is None:
        return [None] * len(QUALITY_COLUMNS)
    return [v for _, q in quality for v in (q.evidence.slug, q.uncertainty_mm)]


class Journal:
    """The station's async handle: every call runs on the journal's own thread, one at a time."""

    def __init__(
        self,
        path: str | Path,
        clock_sync: ClockSync | None = None,
        hold: Callable[[], contextlib.AbstractContextManager[None]] | None = None,
    ) -> None:
        self.path = Path(path)
        self._clock_sync = clock_sync
        # Entered around each call on the journal's thread: on the simulated station,
        # `edge.clock.hold_time` keeps virtual time still while the disk works, as for a measurement.
        self._hold = hold or contextlib.nullcontext
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="journal")
        self._db: JournalDb | None = None
        self._id: str | None = None
        self._final_listeners: list[Callable[[Record], None]] = []

    async def _run(self, fn: Callable[..., _T], *args: Any) -> _T:
        loop = asyncio.get_running_loop()
        with self._hold():
            return await loop.run_in_executor(self._pool, fn, *args)

    @property
    def db(self) -> JournalDb:
        if self._db is None:
            raise JournalError(f"{self.path}: journal is not open")
        return self._db

    async def open(self) -> list[int]:
        """Open (creating if needed) and recover; returns the sequences finalised by recovery."""
        self._db = await self._run(JournalDb, self.path, self._clock_sync)
        recovered = await self._run(self._db.recover)
        self._id = await self.journal_id()
        return recovered

    @property
    def id(self) -> str:
        """`JournalDb.journal_id`, as read when the journal opened."""
        if self._id is None:
            raise JournalError(f"{self.path}: journal is not open")
        return self._id

    async def record_arrival(self, source: str = "", tracking_id: int = 0) -> int:
        return await self._run(self.db.record_arrival, source, tracking_id)

    async def finalise(self, sequence: int, result: BagResult) -> Record:
        rec = await self._run(self.db.finalise, sequence, result)
        for listener in list(self._final_listeners):
            try:
                listener(rec)
            except Exception:  # the record is final whatever a listener does; its bug is logged
                log.exception("journal_listener_failed", sequence=sequence)
        return rec

    def on_final(self, listener: Callable[[Record], None]) -> None:
        """Call ``listener`` (on the event loop, never blocking) with each record made final."""
        self._final_listeners.append(listener)

    async def mark_published(self, sequence: int) -> None:
        await self._run(self.db.mark_published, sequence)

    async def mark_acked(self, sequence: int) -> bool:
        return await self._run(self.db.mark_acked, sequence)

    async def unacked(self) -> list[Record]:
        return await self._run(self.db.unacked)

    async def mark_forwarded(self, sequences: Sequence[int]) -> int:
        return await self._run(self.db.mark_forwarded, list(sequences))

    async def next_bd_seq(self) -> int:
        return await self._run(self.db.next_bd_seq)

    async def unforwarded(self, limit: int) -> list[Record]:
        return await self._run(self.db.unforwarded, limit)

    async def last_forwarded(self, count: int) -> list[Record]:
        return await self._run(self.db.last_forwarded, count)

    async def unforwarded_count(self) -> int:
        return await self._run(self.db.unforwarded_count)

    async def journal_id(self) -> str:
        return await self._run(lambda: self.db.journal_id)

    async def get(self, sequence: int) -> Record | None:
        return await self._run(self.db.get, sequence)

    async def history(self) -> list[Record]:
        return await self._run(self.db.history)

    async def last_sequence(self) -> int:
        return await self._run(self.db.last_sequence)

    async def counts(self) -> dict[str, int]:
        return await self._run(self.db.counts)

    async def aclose(self) -> None:
        """Flush (checkpoint the WAL) and close; safe to call twice."""
        db, self._db = self._db, None
        if db is not None:
            await self._run(db.close)
        self._pool.shutdown(wait=True)


__all__ = [
    "HISTORY_KEYS",
    "MIGRATIONS",
    "SCHEMA_VERSION",
    "Journal",
    "JournalDb",
    "JournalError",
    "Record",
    "wire_sequence",
]
