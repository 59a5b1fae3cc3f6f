"""The journal's promises: one final record per bag, sequences that never repeat, journal before
publish, unacknowledged results published again in order after a restart."""

from __future__ import annotations

import asyncio
import json
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.clock import VirtualClock
from edge.controller.journal import HISTORY_KEYS, Journal, JournalDb, JournalError, Outcome, wire_sequence
from edge.controller.station import ResultPublisher
from edge.fieldbus.base import ResultAcknowledged
from edge.fieldbus.sim import MemoryFieldbus
from edge.results import ReasonCode, ResultStatus

OK = Outcome(
    ResultStatus.OK, length_mm=300.0, width_mm=200.0, height_mm=100.0, volume_l=6.0, cycle_time_ms=9000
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
        db.finalise(seq, Outcome(ResultStatus.FAILED, ReasonCode.ABORTED, "again"))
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
        Outcome(ResultStatus.OK)
    with pytest.raises(ValueError, match="a failed result needs a reason"):
        Outcome(ResultStatus.FAILED)
    with pytest.raises(ValueError, match="not NONE"):
        Outcome(ResultStatus.NONE)


def test_wire_sequence_wraps_past_zero() -> None:
    assert [wire_sequence(s) for s in (1, 65535, 65536, 65537)] == [1, 65535, 1, 2]


def test_a_corrupt_journal_file_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "j.sqlite3"
    bad.write_bytes(b"this is not a database" * 100)
    with pytest.raises(
        JournalError, match=r"j.sqlite3: not a usable journal database \(file is not a database\)"
    ):
        JournalDb(bad)


async def _publisher(tmp_path: Path) -> tuple[Journal, MemoryFieldbus, ResultPublisher, asyncio.Task[None]]:
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.open()
    bus = MemoryFieldbus()
    pub = ResultPublisher(journal, bus, VirtualClock())
    await pub.load()
    return journal, bus, pub, asyncio.ensure_future(pub.run())


async def _settle() -> None:
    for _ in range(50):
        await asyncio.sleep(0)
    await asyncio.sleep(0.05)


@pytest.mark.anyio
async def test_unacknowledged_results_are_published_again_in_order_after_a_restart(tmp_path: Path) -> None:
    # Run 1: three results journalled; the PLC acknowledges only the first before the crash.
    db = JournalDb(tmp_path / "j.sqlite3")
    seqs = [db.record_arrival() for _ in range(3)]
    for s in seqs:
        db.finalise(s, OK)
    db.mark_acked(seqs[0])
    db._db.close()

    journal, bus, pub, task = await _publisher(tmp_path)
    try:
        await _settle()
        assert [r.sequence for r in bus.results] == [seqs[1]]  # one shown at a time, oldest first
        bus.inject(ResultAcknowledged(wire_sequence(seqs[1]), "test"))
        pub.ack(wire_sequence(seqs[1]))
        await _settle()
        assert [r.sequence for r in bus.results] == [seqs[1], seqs[2]]
        bus.inject(ResultAcknowledged(wire_sequence(seqs[2]), "test"))
        pub.ack(wire_sequence(seqs[2]))
        await _settle()
        assert await journal.unacked() == [] and pub.pending == 0
        records = await journal.history()
        assert all(r.published_at and r.acked for r in records[1:])
    finally:
        task.cancel()
        await journal.aclose()


@pytest.mark.anyio
async def test_a_crash_between_journal_and_publish_still_publishes_the_result(tmp_path: Path) -> None:
    db = JournalDb(tmp_path / "j.sqlite3")
    s = db.record_arrival()
    db.finalise(s, Outcome(ResultStatus.REJECTED, ReasonCode.BAG_PARTIAL, "cut off at the image edge"))
    db._db.close()  # died before the publisher saw it

    journal, bus, pub, task = await _publisher(tmp_path)
    try:
        await _settle()
        assert len(bus.results) == 1
        shown = bus.results[0]
        assert (
            shown.sequence == s
            and shown.status is ResultStatus.REJECTED
            and shown.reason is ReasonCode.BAG_PARTIAL
        )
        assert (await journal.get(s)).published_at is not None  # type: ignore[union-attr]
        pub.ack(12345)  # a stale ack changes nothing
        await _settle()
        assert pub.pending == 1
    finally:
        task.cancel()
        await journal.aclose()


def _journal_with_records(tmp_path: Path) -> Path:
    db = JournalDb(tmp_path / "journal.sqlite3")
    a = db.record_arrival("modbus")
    db.finalise(a, OK)
    db.mark_acked(a)
    b = db.record_arrival("modbus")
    db.finalise(b, Outcome(ResultStatus.FAILED, ReasonCode.CAMERA_TIMEOUT, "no frame within 2 s"))
    db.close()
    return tmp_path


def test_history_json_has_the_documented_keys(tmp_path: Path) -> None:
    state = _journal_with_records(tmp_path)
    res = CliRunner().invoke(app, ["history", "--json", "--state-dir", str(state)])
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in res.output.splitlines()]
    assert [r["sequence"] for r in rows] == [1, 2]
    assert tuple(rows[0]) == HISTORY_KEYS
    assert rows[0]["status"] == "ok" and rows[0]["acked"] is True and rows[0]["length_mm"] == 300.0
    assert (
        rows[1]["status"] == "failed" and rows[1]["reason"] == "camera_timeout" and rows[1]["acked"] is False
    )
    assert rows[1]["length_mm"] is None


def test_history_csv_and_since(tmp_path: Path) -> None:
    state = _journal_with_records(tmp_path)
    res = CliRunner().invoke(app, ["history", "--csv", "--state-dir", str(state)])
    assert res.exit_code == 0
    lines = res.output.splitlines()
    assert lines[0].split(",") == list(HISTORY_KEYS) and len(lines) == 3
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
