"""The journal's sequence mark: the last sequence number the station gave a bag, kept in a file
beside the journal (``journal.sqlite3.last-sequence``), so that sequences never start again at 1.

A PLC that remembers sequence numbers takes a repeated one for a result it has already seen
(docs/register-map.md).  If the journal is truncated to nothing, deleted, or replaced by an older
copy, SQLite would hand out 1, 2, 3… again.  So:

* every arrival's sequence is written to the mark (atomically: a new file renamed over the old,
  both synced) after the journal has committed it;
* a journal file that is empty, or missing while its mark says a journal was here, is refused at
  open, naming the file: the operator starts a new journal on purpose, with `edge journal init`,
  which continues from the mark (or from ``--continue-from``);
* an existing journal whose last sequence is behind its mark (a restored backup) has its
  AUTOINCREMENT moved up to the mark when it opens, so the next bag continues from there.

The mark is a safety net, never the record: a mark that cannot be written is logged and the bag
goes on; a mark that cannot be read is refused by name.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from edge.controller.record import JournalError
from edge.log import get_logger

log = get_logger("journal")

MARK_SUFFIX = ".last-sequence"
INIT_HINT = "edge journal init"


@dataclass(frozen=True)
class SequenceMark:
    """What the mark file holds: the last sequence given out, and by which journal."""

    last_sequence: int
    journal_id: str


def mark_path(journal: Path) -> Path:
    return journal.with_name(journal.name + MARK_SUFFIX)


def read_mark(journal: Path) -> SequenceMark | None:
    """The journal's mark, or None when there is none; a mark that is not one is refused by name."""
    path = mark_path(journal)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise JournalError(f"{path}: not a readable sequence mark ({exc}); fix or remove it") from None
    seq, jid = (doc.get("last_sequence"), doc.get("journal_id")) if isinstance(doc, dict) else (None, None)
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0 or not isinstance(jid, str):
        raise JournalError(
            f"{path}: a sequence mark holds last_sequence (an integer >= 0) and journal_id; fix or remove it"
        )
    return SequenceMark(seq, jid)


def write_mark(journal: Path, mark: SequenceMark) -> None:
    """Replace the mark atomically (write, sync, rename, sync the directory); raises OSError."""
    path = mark_path(journal)
    tmp = path.with_name(path.name + ".tmp")
    data = json.dumps({"last_sequence": mark.last_sequence, "journal_id": mark.journal_id}) + "\n"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
    try:
        os.write(fd, data.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def note_sequence(journal: Path, mark: SequenceMark) -> None:
    """`write_mark`, best effort: the journal has the sequence already; a mark that cannot be written
    (a full disk) is logged, and the next arrival tries again."""
    try:
        write_mark(journal, mark)
    except OSError as exc:
        log.warning("sequence_mark_not_written", path=str(mark_path(journal)), error=exc.strerror or str(exc))


def _empty(journal: Path) -> bool:
    """An empty journal: a zero-length file with no write-ahead log that could still hold its pages."""
    wal = journal.with_name(journal.name + "-wal")
    return journal.stat().st_size == 0 and not (wal.exists() and wal.stat().st_size > 0)


def check_not_lost(journal: Path) -> SequenceMark | None:
    """Refuse a journal that was lost (empty, or missing beside a mark); returns the mark."""
    mark = read_mark(journal)
    since = f"the last sequence given out was {mark.last_sequence} ({mark_path(journal)})" if mark else ""
    if journal.exists() and _empty(journal):
        raise JournalError(
            f"{journal}: the journal file is empty (0 bytes), so its results and sequence numbers are lost"
            f"{'; ' + since if since else ''}. A new journal would give out sequence 1 again, which a PLC "
            f"takes for a result it has seen: run `{INIT_HINT}` to start a new journal that continues the "
            "sequence (the empty file is kept beside it)"
        )
    if not journal.exists() and mark is not None:
        raise JournalError(
            f"{journal}: the journal is missing, but {since}. Restore the journal, or run `{INIT_HINT}` to "
            f"start a new one that continues from sequence {mark.last_sequence + 1}"
        )
    return mark


def set_aside(journal: Path) -> Path | None:
    """Move a lost journal's files out of the way (never deleted): ``NAME.lost-<UTC time>``."""
    if not journal.exists():
        return None
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    kept = journal.with_name(f"{journal.name}.lost-{stamp}")
    journal.rename(kept)
    for suffix in ("-wal", "-shm"):
        side = journal.with_name(journal.name + suffix)
        with contextlib.suppress(FileNotFoundError):
            side.rename(kept.with_name(kept.name + suffix))
    return kept
