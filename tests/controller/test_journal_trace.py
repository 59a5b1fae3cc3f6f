"""Schema 4: the PLC's tracking ID is journalled with the bag, the clock's sync state with its
final record, and a schema-3 journal is migrated without losing a row."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from edge.clock import FixedClockSync
from edge.controller.journal import HISTORY_KEYS, Journal, JournalDb
from edge.controller.publisher import to_result
from edge.fieldbus.base import FieldbusValueError
from edge.results import BagResult, ReasonCode, ResultStatus

OK = BagResult(ResultStatus.OK, length_mm=300.0, width_mm=200.0, height_mm=100.0, cycle_time_ms=9000)


def test_tracking_id_and_clock_state_are_journalled_and_published(tmp_path: Path) -> None:
    sync = FixedClockSync(False)
    db = JournalDb(tmp_path / "j.sqlite3", clock_sync=sync)
    a = db.record_arrival("modbus", 4_000_000_123)
    b = db.record_arrival("gpio")
    db.finalise(a, OK)
    sync.value = True
    db.finalise(b, OK)
    db.close()
    db = JournalDb(tmp_path / "j.sqlite3", clock_sync=sync)  # read back from the file
    ra, rb = db.get(a), db.get(b)
    assert ra is not None and rb is not None
    assert (ra.tracking_id, ra.clock_synced) == (4_000_000_123, False)
    assert (rb.tracking_id, rb.clock_synced) == (0, True)
    res = to_result(ra)
    assert (res.tracking_id, res.clock_synced) == (4_000_000_123, False)
    assert ra.as_json()["tracking_id"] == 4_000_000_123 and ra.as_json()["clock_synced"] is False
    assert tuple(ra.as_row()) == HISTORY_KEYS
    db.close()


def test_a_pending_bag_has_its_tracking_id_and_recovery_stamps_the_clock_state(tmp_path: Path) -> None:
    db = JournalDb(tmp_path / "j.sqlite3", clock_sync=FixedClockSync(False))
    seq = db.record_arrival("modbus", 17)
    rec = db.get(seq)
    assert rec is not None and (rec.tracking_id, rec.clock_synced, rec.final) == (17, None, False)
    assert db.recover() == [seq]
    rec = db.get(seq)
    assert rec is not None and rec.reason == "aborted" and (rec.tracking_id, rec.clock_synced) == (17, False)
    db.close()


@pytest.mark.parametrize("bad", [-1, 2**32, True, 1.5])
def test_a_tracking_id_that_is_not_a_uint32_is_refused_before_a_row_is_made(
    tmp_path: Path, bad: object
) -> None:
    db = JournalDb(tmp_path / "j.sqlite3", clock_sync=FixedClockSync(True))
    with pytest.raises(
        FieldbusValueError, match=rf"journal arrival: tracking_id {bad!r} is outside 0\.\.4294967295"
    ):
        db.record_arrival("modbus", bad)  # type: ignore[arg-type]
    assert db.last_sequence() == 0
    db.close()


def test_a_schema_3_journal_is_migrated_keeping_every_row(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite3"
    db = JournalDb(path, clock_sync=FixedClockSync(True))
    done = db.record_arrival("modbus")
    db.finalise(done, BagResult(ResultStatus.REJECTED, ReasonCode.BAG_PARTIAL, "cut"))
    db.mark_acked(done)
    db.record_arrival("modbus")  # pending at the upgrade
    db.close()
    raw = sqlite3.connect(path)
    raw.execute("ALTER TABLE results DROP COLUMN tracking_id")
    raw.execute("ALTER TABLE results DROP COLUMN clock_synced")
    raw.execute("UPDATE meta SET value='3' WHERE key='schema'")
    raw.commit()
    before = raw.execute("SELECT * FROM results ORDER BY sequence").fetchall()
    raw.close()
    db = JournalDb(path, clock_sync=FixedClockSync(True))
    raw = sqlite3.connect(path)
    after = raw.execute("SELECT * FROM results ORDER BY sequence").fetchall()
    schema = raw.execute("SELECT value FROM meta WHERE key='schema'").fetchone()[0]
    raw.close()
    assert schema == "4"
    assert [row[:-2] for row in after] == before and all(row[-2:] == (None, None) for row in after)
    old = db.get(done)
    assert old is not None and (old.tracking_id, old.clock_synced, old.acked) == (0, None, True)
    assert to_result(old).clock_synced is None  # the registers say "not known"
    db.close()


@pytest.mark.anyio
async def test_the_async_journal_takes_the_tracking_id_too(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "j.sqlite3", clock_sync=FixedClockSync(True))
    await journal.open()
    try:
        seq = await journal.record_arrival("modbus", 99)
        rec = await journal.finalise(seq, OK)
        assert (rec.tracking_id, rec.clock_synced) == (99, True)
    finally:
        await journal.aclose()
