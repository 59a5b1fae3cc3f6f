"""SQLite the way every durable file of the station opens it: the result journal
(`edge.controller.journal`) and the fleet host's record (`edge.fleet.record`).

WAL with ``synchronous=FULL`` (a committed row survives a power cut), a busy timeout for readers
beside the writer, rows by name, and explicit ``BEGIN IMMEDIATE`` transactions.
"""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Iterator
from pathlib import Path

from edge.errors import EdgeError


def open_durable(
    path: Path, error: type[EdgeError], what: str, *, kind: str | None = None, create: bool = True
) -> sqlite3.Connection:
    """``path`` opened (its directory made when ``create``) with the pragmas above; ``error`` naming
    the file and ``what`` it is when it cannot be opened, or is not a usable ``kind`` (default: what)."""
    try:
        if create:
            path.parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    except (OSError, sqlite3.Error) as exc:
        raise error(f"{path}: cannot open the {what} ({exc})") from None
    try:
        db.row_factory = sqlite3.Row
        db.execute("PRAGMA busy_timeout=5000")
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
    except sqlite3.DatabaseError as exc:
        db.close()
        raise error(f"{path}: not a usable {kind or what} ({exc})") from None
    return db


@contextlib.contextmanager
def transaction(db: sqlite3.Connection) -> Iterator[None]:
    """One write transaction: committed when the block ends, rolled back when it raises."""
    db.execute("BEGIN IMMEDIATE")
    try:
        yield
    except BaseException:
        db.execute("ROLLBACK")
        raise
    db.execute("COMMIT")


__all__ = ["open_durable", "transaction"]
