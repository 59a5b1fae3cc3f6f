"""The journal's promises: one final record per bag, sequences that never repeat, journal before
publish, unacknowledged results published again in order after a restart."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.controller.cli import EVIDENCE_ABBREVIATIONS, dimension_cells, evidence_cell
from edge.controller.journal import (
    HISTORY_KEYS,
    MIGRATIONS,
    SCHEMA_VERSION,
    Journal,
    JournalDb,
    JournalError,
    Record,
    wire_sequence,
)
from edge.controller.publisher import to_result
from edge.results import BagResult, DimensionQuality, Evidence, Quality, ReasonCode, ResultStatus

OK = BagResult(
    ResultStatus.OK, length_mm=300.0, width_mm=200.0, height_mm=100.0, volume_l=6.0, cycle_time_ms=9000
)
QUALITY = Quality(
    DimensionQuality(Evidence.SEEN_FACE, 1.25),
    DimensionQuality(Evidence.FREE_SPACE, 2.5),
    DimensionQuality(Evidence.MODEL, 4.75),
)
OK_Q = BagResult(
    ResultStatus.OK,
    length_mm=300.0,
    width_mm=200.0,
    height_mm=100.0,
    volume_l=6.0,
    cycle_time_ms=9000,
    quality=QUALITY,
)


def test_every_bag_gets_exactly_one_final_record(tmp_path: Path) -> None:
    db = JournalDb(tmp_path / "j.sqlite3")
    seq = db.record_arrival("modbus")
    assert db.get(seq) is not None and not db.get(seq).final  # type: ignore[union-attr]
    rec = db.finalise(seq, OK)
    assert rec.final and rec.status == "ok" and rec.length_mm == 300.0 and not rec.acked
    with pytest.raises(
        JournalError, match=f"cannot finalise sequence {seq}: it already has its final record"
    ):
        db.finalise(seq, BagResult(ResultStatus.FAILED, ReasonCode.ABORTED, "again"))
    with pytest.raises(JournalError, match="cannot finalise sequence 99: no such bag"):
        db.finalise(99, OK)
    assert db.get(seq).status == "ok"  # type: ignore[union-attr]
    db.close()


def test_sequences_only_grow_also_across_restarts_and_deletes(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    db = JournalDb(path)
    first = [db.record_arrival() for _ in range(3)]
    db.close()
    # Someone prunes the newest row by hand; its number must still never come back.
    raw = sqlite3.connect(path)
    raw.execute("DELETE FROM results WHERE sequence = ?", (first[-1],))
    raw.commit()
    raw.close()
    db = JournalDb(path)
    nxt = db.record_arrival()
    assert first == [1, 2, 3] and nxt == 4
    db.close()


def test_a_bag_cut_short_by_a_crash_is_finalised_as_failed_on_restart(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    db = JournalDb(path)
    done = db.record_arrival()
    db.finalise(done, OK)
    cut = db.record_arrival()  # the process dies here, mid-cycle
    db._db.close()  # no orderly close: the WAL is all there is

    db = JournalDb(path)
    assert db.recover() == [cut]
    rec = db.get(cut)
    assert rec is not None and rec.final and rec.status == "failed" and rec.reason == "aborted"
    assert db.recover() == []  # idempotent
    assert [r.sequence for r in db.unacked()] == [done, cut]
    db.close()


def test_acks_are_recorded_once(tmp_path: Path) -> None:
    db = JournalDb(tmp_path / "j.sqlite3")
    s = db.record_arrival()
    assert not db.mark_acked(s)  # not final yet: nothing to acknowledge
    db.finalise(s, OK)
    assert db.mark_acked(s) and not db.mark_acked(s)
    assert db.unacked() == []
    db.close()


def test_outcome_rules() -> None:
    with pytest.raises(ValueError, match="an ok result needs length, width and height"):
        BagResult(ResultStatus.OK)
    with pytest.raises(ValueError, match="a failed result needs a reason"):
        BagResult(ResultStatus.FAILED)
    with pytest.raises(ValueError, match="not NONE"):
        BagResult(ResultStatus.NONE)


def test_wire_sequence_wraps_past_zero() -> None:
    assert [wire_sequence(s) for s in (1, 65535, 65536, 65537)] == [1, 65535, 1, 2]


def test_a_corrupt_journal_file_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "j.sqlite3"
    bad.write_bytes(b"this is not a database" * 100)
    with pytest.raises(
        JournalError, match=r"j.sqlite3: not a usable journal database \(file is not a database\)"
    ):
        JournalDb(bad)


def _journal_with_records(tmp_path: Path) -> Path:
    db = JournalDb(tmp_path / "journal.sqlite3")
    a = db.record_arrival("modbus")
    db.finalise(a, OK_Q)
    db.mark_acked(a)
    b = db.record_arrival("modbus")
    db.finalise(b, BagResult(ResultStatus.FAILED, ReasonCode.CAMERA_TIMEOUT, "no frame within 2 s"))
    db.close()
    return tmp_path


def test_history_json_has_the_documented_keys(tmp_path: Path) -> None:
    state = _journal_with_records(tmp_path)
    res = CliRunner().invoke(app, ["history", "--json", "--state-dir", str(state)])
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in res.output.splitlines()]
    assert [r["sequence"] for r in rows] == [1, 2]
    # The JSON has the CSV's columns, with the quality as two objects keyed by dimension.
    flat = HISTORY_KEYS.index("length_evidence")
    assert tuple(rows[0]) == (*HISTORY_KEYS[:flat], "evidence", "uncertainty_mm")
    assert rows[0]["status"] == "ok" and rows[0]["acked"] is True and rows[0]["length_mm"] == 300.0
    assert rows[0]["evidence"] == {"length": "seen_face", "width": "free_space", "height": "model"}
    assert rows[0]["uncertainty_mm"] == {"length": 1.25, "width": 2.5, "height": 4.75}
    assert (
        rows[1]["status"] == "failed" and rows[1]["reason"] == "camera_timeout" and rows[1]["acked"] is False
    )
    assert rows[1]["length_mm"] is None
    assert (rows[1]["evidence"], rows[1]["uncertainty_mm"]) == (None, None)


def test_history_csv_and_since(tmp_path: Path) -> None:
    state = _journal_with_records(tmp_path)
    res = CliRunner().invoke(app, ["history", "--csv", "--state-dir", str(state)])
    assert res.exit_code == 0
    lines = res.output.splitlines()
    assert lines[0].split(",") == list(HISTORY_KEYS) and len(lines) == 3
    assert HISTORY_KEYS[-6:] == (
        "length_evidence", "width_evidence", "height_evidence",
        "length_uncertainty_mm", "width_uncertainty_mm", "height_uncertainty_mm",
    )  # fmt: skip
    assert lines[1].endswith(",seen_face,free_space,model,1.25,2.5,4.75")
    assert lines[2].endswith(",,,,,,")  # the failed bag has no quality
    res = CliRunner().invoke(
        app, ["history", "--json", "--since", "2999-01-01T00:00:00", "--state-dir", str(state)]
    )
    assert res.exit_code == 0 and res.output == ""
    res = CliRunner().invoke(app, ["history", "--json", "--since", "1h", "--state-dir", str(state)])
    assert len(res.output.splitlines()) == 2


def test_history_bad_input_is_a_clear_error(tmp_path: Path) -> None:
    state = _journal_with_records(tmp_path)
    res = CliRunner().invoke(app, ["history", "--since", "yesterday-ish", "--state-dir", str(state)])
    assert res.exit_code == 2
    assert "--since 'yesterday-ish': not a time" in res.output
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "journal.sqlite3").write_bytes(b"\0garbage" * 64)
    res = CliRunner().invoke(app, ["history", "--state-dir", str(tmp_path / "bad")])
    assert res.exit_code == 2 and "not a usable journal database" in res.output
    assert "Traceback" not in res.output
    res = CliRunner().invoke(app, ["history", "--state-dir", str(tmp_path / "nowhere")])
    assert res.exit_code == 2 and "no journal here" in res.output


# -- quality: evidence and uncertainty per dimension (schema 2) ---------------------------------------


def test_quality_round_trips_through_the_journal(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    db = JournalDb(path)
    seq = db.record_arrival()
    assert db.finalise(seq, OK_Q).quality == QUALITY
    db.close()
    db = JournalDb(path)  # read back from the file, not from what finalise returned
    rec = db.get(seq)
    assert rec is not None and rec.quality == QUALITY
    assert rec.as_json()["uncertainty_mm"] == {"length": 1.25, "width": 2.5, "height": 4.75}
    row = rec.as_row()
    assert tuple(row) == HISTORY_KEYS
    dims = ("length", "width", "height")
    assert [row[f"{d}_evidence"] for d in dims] == ["seen_face", "free_space", "model"]
    assert [row[f"{d}_uncertainty_mm"] for d in dims] == [1.25, 2.5, 4.75]
    assert to_result(rec).quality == QUALITY  # what the buses are given
    db.close()


def test_rows_without_quality_read_as_none(tmp_path: Path) -> None:
    db = JournalDb(tmp_path / "j.sqlite3")
    ok, failed = db.record_arrival(), db.record_arrival()
    db.finalise(ok, OK)  # an ok result from a pipeline that reported no quality
    db.finalise(failed, BagResult(ResultStatus.FAILED, ReasonCode.CAMERA_TIMEOUT, "no frame"))
    pending = db.record_arrival()
    for seq in (ok, failed, pending):
        rec = db.get(seq)
        assert rec is not None and rec.quality is None
        assert (rec.as_json()["evidence"], rec.as_json()["uncertainty_mm"]) == (None, None)
        assert all(rec.as_row()[k] is None for k in HISTORY_KEYS[-6:])
        if rec.final:
            assert to_result(rec).quality is None
    db.close()


def test_a_low_confidence_rejection_keeps_the_quality_that_rejected_it(tmp_path: Path) -> None:
    low = Quality(QUALITY.length, QUALITY.width, DimensionQuality(Evidence.MODEL, 11.0))
    db = JournalDb(tmp_path / "j.sqlite3")
    seq = db.record_arrival()
    rec = db.finalise(
        seq,
        BagResult(
            ResultStatus.REJECTED, ReasonCode.LOW_CONFIDENCE, "height is known only to ±11.0 mm", quality=low
        ),
    )
    assert (rec.status, rec.reason, rec.length_mm, rec.quality) == ("rejected", "low_confidence", None, low)
    shown = to_result(rec)
    assert shown.reason is ReasonCode.LOW_CONFIDENCE and shown.quality == low
    db.close()


#: The journal as release 1 created it (schema 1), verbatim: the migration's starting point.
_SCHEMA_V1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE results (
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
    acked_at      TEXT
);
CREATE INDEX results_unacked ON results (sequence) WHERE acked_at IS NULL;
INSERT INTO meta VALUES ('schema', '1');
"""


def _v1_journal(path: Path) -> None:
    """A field station's schema-1 journal: an acked ok bag, an unacked rejection, a bag cut short,
    and a deleted row, so the next sequence (5) is not simply max + 1."""
    raw = sqlite3.connect(path)
    raw.executescript(_SCHEMA_V1)
    t = "2026-11-02T08:00:00.000+00:00"
    rows = [
        (t, 1, t, "ok", None, "", 612.3, 401.7, 152.4, 30.1, 9100, "bag-00000001", t, t),
        (t, 1, t, "rejected", "bag_partial", "cut", None, None, None, None, 9000, "bag-00000002", t, None),
        (t, 1, t, "ok", None, "", 600.0, 400.0, 150.0, 29.0, 9000, "bag-00000003", t, t),
        (t, 0, None, None, None, None, None, None, None, None, None, None, None, None),
    ]  # fmt: skip
    raw.executemany(
        "INSERT INTO results (arrived_at, source, final, finished_at, status, reason, message, length_mm, "
        "width_mm, height_mm, volume_l, cycle_time_ms, capture_id, published_at, acked_at) "
        "VALUES (?, 'modbus', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        rows,
    )
    raw.execute("DELETE FROM results WHERE sequence = 3")
    raw.commit()
    raw.close()


def _columns(path: Path) -> list[tuple[str, str]]:
    raw = sqlite3.connect(path)
    try:
        return [(r[1], r[2]) for r in raw.execute("PRAGMA table_info(results)")]
    finally:
        raw.close()


def _schema(path: Path) -> str:
    raw = sqlite3.connect(path)
    try:
        return str(raw.execute("SELECT value FROM meta WHERE key='schema'").fetchone()[0])
    finally:
        raw.close()


def test_a_version_1_journal_is_migrated_in_place_keeping_history_and_sequences(tmp_path: Path) -> None:
    from structlog.testing import capture_logs

    path = tmp_path / "j.sqlite3"
    _v1_journal(path)
    with capture_logs() as logs:
        db = JournalDb(path)
    assert [e for e in logs if e["event"] == "journal_migrated"] == [
        {
            "event": "journal_migrated",
            "log_level": "info",
            "component": "journal",
            "path": str(path),
            "from_schema": 1,
            "to_schema": 4,
        }
    ]
    # History, acks and the publish queue are as they were; old rows have no quality.
    history = db.history()
    assert [(r.sequence, r.status, r.acked) for r in history] == [
        (1, "ok", True),
        (2, "rejected", False),
        (4, None, False),
    ]
    assert history[0].length_mm == 612.3 and all(r.quality is None for r in history)
    assert history[0].as_json()["evidence"] is None
    assert db.recover() == [4]  # the bag cut short before the upgrade is finalised as before
    assert [r.sequence for r in db.unacked()] == [2, 4]
    # Sequences carry on past the deleted row; new bags get their quality.
    seq = db.record_arrival()
    assert seq == 5 and db.last_sequence() == 5
    assert db.finalise(seq, OK_Q).quality == QUALITY
    db.close()
    assert _schema(path) == str(SCHEMA_VERSION) == "4"
    fresh = tmp_path / "fresh.sqlite3"
    JournalDb(fresh).close()
    assert _columns(path) == _columns(fresh), "a migrated journal has exactly a new one's columns"
    # Opened again: already current, nothing to migrate, the new row is there.
    with capture_logs() as logs:
        db = JournalDb(path)
    assert not [e for e in logs if e["event"] == "journal_migrated"]
    assert db.get(5).quality == QUALITY  # type: ignore[union-attr]
    db.close()


def test_a_migration_that_fails_leaves_the_journal_as_it_was(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    _v1_journal(path)
    raw = sqlite3.connect(path)
    raw.execute("ALTER TABLE results ADD COLUMN width_evidence TEXT")  # someone's hand-made column
    raw.commit()
    raw.close()
    before = _columns(path)
    with pytest.raises(
        JournalError,
        match=r"j\.sqlite3: not a usable journal database \(duplicate column name: width_evidence\)",
    ):
        JournalDb(path)
    assert _schema(path) == "1" and _columns(path) == before, "nothing half-migrated"


def test_there_is_one_migration_for_every_older_schema() -> None:
    assert sorted(MIGRATIONS) == list(range(1, SCHEMA_VERSION))


@pytest.mark.parametrize("found", ["5", "17", "0", "two"])
def test_a_journal_of_an_unknown_schema_is_refused_untouched(tmp_path: Path, found: str) -> None:
    path = tmp_path / "j.sqlite3"
    JournalDb(path).close()
    raw = sqlite3.connect(path)
    raw.execute("UPDATE meta SET value=? WHERE key='schema'", (found,))
    raw.commit()
    raw.close()
    with pytest.raises(JournalError) as err:
        JournalDb(path)
    assert str(err.value) == f"{path}: journal schema {found} is not the supported 4"
    assert _schema(path) == found


def _corrupt(path: Path, sql: str, *args: object) -> None:
    raw = sqlite3.connect(path)
    raw.execute(sql, args)
    raw.commit()
    raw.close()


@pytest.mark.parametrize(
    ("sql", "args", "why"),
    [
        (
            "UPDATE results SET width_evidence=? WHERE sequence=2",
            ("seen_sideways",),
            "sequence 2 has a bad width quality: unknown evidence kind 'seen_sideways'",
        ),
        (
            "UPDATE results SET length_uncertainty_mm=? WHERE sequence=2",
            (float("inf"),),
            "sequence 2 has a bad length quality: uncertainty inf mm is not a non-negative number",
        ),
        (
            "UPDATE results SET height_uncertainty_mm=? WHERE sequence=2",
            ("about 3",),
            "sequence 2 has a bad height quality: could not convert string to float: 'about 3'",
        ),
        (
            "UPDATE results SET height_evidence=NULL, height_uncertainty_mm=NULL WHERE sequence=?",
            (2,),
            "sequence 2 has a partial quality (height_evidence, height_uncertainty_mm empty)",
        ),
    ],
)
def test_a_corrupt_quality_is_a_journal_error_naming_the_sequence(
    tmp_path: Path, sql: str, args: tuple[object, ...], why: str
) -> None:
    path = tmp_path / "journal.sqlite3"  # where `edge history --state-dir` looks
    db = JournalDb(path)
    for _ in range(3):
        db.finalise(db.record_arrival(), OK_Q)
    db.close()
    _corrupt(path, sql, *args)
    db = JournalDb(path)
    try:
        assert db.get(1) is not None and db.get(3) is not None  # the other rows still read
        for read in (lambda: db.get(2), db.history, db.unacked):
            with pytest.raises(JournalError) as err:
                read()
            assert str(err.value) == f"{path}: {why}"
    finally:
        db.close()
    res = CliRunner().invoke(app, ["history", "--json", "--state-dir", str(tmp_path)])
    assert res.exit_code == 2 and f"error: {path}: {why}" in res.output and "Traceback" not in res.output


def test_the_database_refuses_a_negative_uncertainty(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    db = JournalDb(path)
    db.finalise(db.record_arrival(), OK_Q)
    db.close()
    with pytest.raises(sqlite3.IntegrityError, match="CHECK constraint failed"):
        _corrupt(path, "UPDATE results SET width_uncertainty_mm=-1.0 WHERE sequence=1")


def test_the_history_table_shows_value_uncertainty_and_evidence(tmp_path: Path) -> None:
    assert set(EVIDENCE_ABBREVIATIONS) == set(Evidence)
    assert dimension_cells((412.34, 300.0, 99.96), QUALITY) == ["412.3 ±1.2", "300.0 ±2.5", "100.0 ±4.8"]
    assert dimension_cells((None, None, None), QUALITY) == ["±1.2", "±2.5", "±4.8"]  # low_confidence
    assert dimension_cells((412.34, None, None), None) == ["412.3", "", ""]
    assert evidence_cell(QUALITY) == "face/free/model" and evidence_cell(None) == ""
    state = _journal_with_records(tmp_path)
    res = CliRunner().invoke(app, ["history", "--state-dir", str(state)])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert max(len(line) for line in lines[1:]) <= 80  # below the journal path: no wrapping
    assert lines[1].split() == ["seq", "UTC", "result", "L×W×H", "mm", "±1σ", "mm", "evid", "s", "ack"]
    ok, failed = (line.split() for line in lines[3:5])
    assert ok[0] == "1" and ok[2:] == ["ok", "300×200×100", "1.2/2.5/4.8", "F/f/M", ok[-2], "yes"]
    assert failed[0] == "2" and failed[2:4] == ["fail", "camera_timeout"] and failed[-1] == "no"
    assert lines[-1].startswith("evidence: F seen face, f free space, M model")


def test_store_and_forward_marks_what_the_broker_took_and_survives_a_reopen(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    db = JournalDb(path)
    journal_id = db.journal_id
    assert len(journal_id) == 16
    for _ in range(5):
        db.finalise(db.record_arrival(), OK_Q)
    db.record_arrival()  # pending: never forwarded until final
    assert [r.sequence for r in db.unforwarded(10)] == [1, 2, 3, 4, 5] and db.unforwarded_count() == 5
    assert [r.sequence for r in db.unforwarded(2)] == [1, 2]
    assert db.mark_forwarded([1, 2, 3]) == 3 and db.mark_forwarded([3]) == 0, "a second mark is no change"
    assert db.mark_forwarded([6]) == 0, "a pending bag cannot be forwarded"
    assert [r.sequence for r in db.last_forwarded(2)] == [2, 3]
    assert db.get(1).forwarded_at is not None  # type: ignore[union-attr]
    assert [db.next_bd_seq() for _ in range(3)] == [0, 1, 2]
    db.close()
    db = JournalDb(path)
    assert db.journal_id == journal_id, "the id is made once"
    assert [r.sequence for r in db.unforwarded(10)] == [4, 5]
    assert db.next_bd_seq() == 3, "a restarted station never reuses a bdSeq"
    db.close()


def test_bd_seq_wraps_at_255(tmp_path: Path) -> None:
    db = JournalDb(tmp_path / "j.sqlite3")
    seqs = [db.next_bd_seq() for _ in range(258)]
    assert seqs[255:] == [255, 0, 1]
    db.close()


def test_a_schema_2_journal_is_migrated_and_forwards_its_history(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    db = JournalDb(path)
    db.finalise(db.record_arrival(), OK_Q)
    db.close()
    raw = sqlite3.connect(path)
    raw.execute("DROP INDEX results_unforwarded")
    raw.execute("ALTER TABLE results DROP COLUMN forwarded_at")
    raw.execute("ALTER TABLE results DROP COLUMN tracking_id")  # and schema 4's columns
    raw.execute("ALTER TABLE results DROP COLUMN clock_synced")
    raw.execute("DELETE FROM meta WHERE key='journal_id'")
    raw.execute("UPDATE meta SET value='2' WHERE key='schema'")
    raw.commit()
    raw.close()
    db = JournalDb(path)
    assert _schema(path) == "4" and [r.sequence for r in db.unforwarded(10)] == [1]
    assert len(db.journal_id) == 16
    db.close()


@pytest.mark.anyio
async def test_a_listener_that_fails_does_not_undo_the_final_record(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.open()
    seen = []

    def broken(rec: Record) -> None:
        raise RuntimeError("a bug in a listener")

    journal.on_final(broken)
    journal.on_final(lambda rec: seen.append(rec.sequence))
    seq = await journal.record_arrival()
    rec = await journal.finalise(seq, OK_Q)
    assert rec.final and seen == [seq], "the next listener still hears of it"
    await journal.aclose()


@pytest.mark.anyio
async def test_virtual_time_stands_still_while_the_journal_works(tmp_path: Path) -> None:
    # On the simulated station the journal holds the virtual clock around each call on its thread
    # (as a measurement does): a timer elsewhere does not run on while the disk works, so a test or a
    # handshake timeout in virtual seconds does not expire in a commit's real milliseconds.
    import asyncio
    import time

    from edge.clock import VirtualClock

    clock = VirtualClock()
    ticks: list[float] = []

    async def timer() -> None:
        while True:
            await clock.sleep(1.0)
            ticks.append(clock.now())

    def slow_commit() -> int:
        time.sleep(0.2)  # a commit on a slow card
        return 7

    journal = Journal(tmp_path / "journal.sqlite3", hold=clock.hold)
    running = asyncio.ensure_future(timer())
    try:
        await journal.open()
        before = clock.now()
        assert await journal._run(slow_commit) == 7
        assert clock.now() == before  # no virtual second went by during the 0.2 s of real work
        unheld = Journal(tmp_path / "other.sqlite3")
        await unheld.open()
        await unheld._run(slow_commit)
        assert clock.now() > before + 10.0  # without the hold, virtual time races on meanwhile
        await unheld.aclose()
    finally:
        running.cancel()
        await journal.aclose()
