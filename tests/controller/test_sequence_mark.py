"""A lost journal never starts its sequence numbers again at 1 (`edge.controller.sequence_mark`; issue
18: a zero-length journal file silently started a new journal)."""

from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import pytest
from structlog.testing import capture_logs
from typer.testing import CliRunner

from edge.cli import app
from edge.controller import sequence_mark
from edge.controller.journal import JournalDb, JournalError
from edge.controller.journal_cli import init_journal
from edge.controller.sequence_mark import mark_path, read_mark

runner = CliRunner()


def _journal(tmp_path: Path, arrivals: int) -> Path:
    path = tmp_path / "journal.sqlite3"
    db = JournalDb(path)
    for _ in range(arrivals):
        db.record_arrival("test")
    db.close()
    return path


def test_every_arrival_is_marked_after_it_is_committed(tmp_path: Path) -> None:
    path = _journal(tmp_path, 3)
    db = JournalDb(path)
    mark = read_mark(path)
    assert mark is not None and mark.last_sequence == 3 and mark.journal_id == db.journal_id
    db.close()
    assert json.loads(mark_path(path).read_text()) == {"last_sequence": 3, "journal_id": mark.journal_id}


def test_a_zero_length_journal_is_refused_by_name_and_left_as_it_is(tmp_path: Path) -> None:
    path = _journal(tmp_path, 5)
    path.write_bytes(b"")
    for side in ("-wal", "-shm"):
        path.with_name(path.name + side).unlink(missing_ok=True)
    with pytest.raises(JournalError) as info:
        JournalDb(path)
    msg = str(info.value)
    assert str(path) in msg and "is empty (0 bytes)" in msg
    assert "the last sequence given out was 5" in msg and "edge journal init" in msg
    assert path.stat().st_size == 0  # nothing was written into it


def test_a_zero_length_journal_without_a_mark_is_refused_too(tmp_path: Path) -> None:
    path = tmp_path / "journal.sqlite3"
    path.write_bytes(b"")
    with pytest.raises(JournalError, match=r"is empty \(0 bytes\).*edge journal init"):
        JournalDb(path)


def test_journal_init_continues_the_sequence_and_keeps_the_lost_file(tmp_path: Path) -> None:
    path = _journal(tmp_path, 5)
    path.write_bytes(b"")
    for side in ("-wal", "-shm"):
        path.with_name(path.name + side).unlink(missing_ok=True)
    r = runner.invoke(app, ["journal", "init", "--state-dir", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert "the next bag gets sequence 6" in r.stdout
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("journal.sqlite3.lost-")]
    assert len(kept) == 1 and kept[0].stat().st_size == 0
    db = JournalDb(path)
    assert db.record_arrival("after") == 6
    db.close()


def test_a_deleted_journal_beside_its_mark_is_refused_then_started_anew_on_purpose(tmp_path: Path) -> None:
    path = _journal(tmp_path, 4)
    for p in list(tmp_path.glob("journal.sqlite3*")):
        if p != mark_path(path):
            p.unlink()
    with pytest.raises(JournalError, match=r"the journal is missing, but the last sequence given out was 4"):
        JournalDb(path)
    nxt, kept = init_journal(path)
    assert (nxt, kept) == (5, None)


def test_continue_from_takes_the_plcs_last_sequence_when_it_is_higher(tmp_path: Path) -> None:
    path = tmp_path / "journal.sqlite3"
    path.write_bytes(b"")  # an old release's journal, lost before marks existed
    r = runner.invoke(app, ["journal", "init", "--state-dir", str(tmp_path), "--continue-from", "41234"])
    assert r.exit_code == 0, r.output
    db = JournalDb(path)
    assert db.record_arrival() == 41235
    db.close()


def test_init_never_replaces_a_journal_that_is_whole(tmp_path: Path) -> None:
    path = _journal(tmp_path, 2)
    before = path.read_bytes()
    r = runner.invoke(app, ["journal", "init", "--state-dir", str(tmp_path)])
    assert r.exit_code == 2
    assert "a journal is here, with 2 records up to sequence 2; nothing to do" in r.stderr
    assert path.read_bytes() == before and not list(tmp_path.glob("*.lost-*"))


def test_a_restored_older_copy_continues_after_the_mark(tmp_path: Path) -> None:
    path = _journal(tmp_path, 3)
    backup = tmp_path / "backup.sqlite3"
    db = JournalDb(path)
    db.close()  # checkpointed: the file alone is the journal
    shutil.copy(path, backup)
    db = JournalDb(path)
    db.record_arrival()
    db.record_arrival()  # 4, 5: marked
    db.close()
    shutil.copy(backup, path)  # the operator restores yesterday's copy
    with capture_logs() as logs:
        db = JournalDb(path)
    assert db.record_arrival() == 6  # not 4 again
    db.close()
    assert [e["event"] for e in logs if e["log_level"] == "warning"] == ["journal_sequence_advanced"]


def test_a_mark_that_cannot_be_written_does_not_stop_the_bag(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _journal(tmp_path, 1)

    def full(journal: Path, mark: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(sequence_mark, "write_mark", full)
    db = JournalDb(path)
    with capture_logs() as logs:
        assert db.record_arrival() == 2
    assert db.get(2) is not None  # the journal has it
    db.close()
    assert [(e["event"], e["error"]) for e in logs] == [
        ("sequence_mark_not_written", "No space left on device")
    ]


@pytest.mark.parametrize("content", ["", "not json", '{"last_sequence": -1, "journal_id": "x"}', "[1, 2]"])
def test_a_mark_that_is_not_one_is_refused_by_name(tmp_path: Path, content: str) -> None:
    path = _journal(tmp_path, 1)
    mark_path(path).write_text(content)
    with pytest.raises(
        JournalError, match=r"journal\.sqlite3\.last-sequence: (not a readable|a sequence mark)"
    ):
        JournalDb(path)


def test_the_station_refuses_to_start_on_an_empty_journal(tmp_path: Path) -> None:
    (tmp_path / "journal.sqlite3").write_bytes(b"")
    r = runner.invoke(app, ["run", "--sim", "--bags", "1", "--time-scale", "0", "--state-dir", str(tmp_path)])
    assert r.exit_code != 0
    assert "journal.sqlite3: the journal file is empty (0 bytes)" in r.stderr
    assert "Traceback" not in r.output
    assert (tmp_path / "journal.sqlite3").stat().st_size == 0
