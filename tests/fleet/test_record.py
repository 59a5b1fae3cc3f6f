"""The fleet record: one row per bag, however often it comes; refuses files that are not one."""

from __future__ import annotations

import csv
import io
import sqlite3
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import structlog
from structlog.testing import capture_logs

from edge.fleet.bags import BAG_COLUMNS, FleetBag
from edge.fleet.record import FleetRecord, FleetRecordError
from tests.fleet.sparkplug_node import GROUP, JOURNAL, NODE, T0_MS


@pytest.fixture(autouse=True)
def _fresh_structlog() -> Iterator[None]:
    """Other tests (the CLI's root callback) leave structlog at warning; capture_logs needs info."""
    structlog.reset_defaults()
    yield
    structlog.reset_defaults()


def bag(sequence: int, **changes: object) -> FleetBag:
    base = FleetBag(
        group_id=GROUP,
        edge_node_id=NODE,
        journal=JOURNAL,
        sequence=sequence,
        status="ok",
        reason="",
        length_mm=1200.0,
        width_mm=650.0,
        height_mm=300.25,
        volume_l=234.1,
        length_uncertainty_mm=2.5,
        width_uncertainty_mm=None,
        height_uncertainty_mm=1.25,
        cycle_time_ms=1800,
        finished_at_ms=T0_MS + 1000 * sequence,
        received_ms=T0_MS + 1000 * sequence + 40,
        historical=False,
        bd_seq=3,
    )
    return replace(base, **changes)  # type: ignore[arg-type]


def test_a_bag_is_recorded_once_and_reads_back_equal(tmp_path: Path) -> None:
    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        assert record.add(bag(1)) is True
        with capture_logs() as logs:
            # The same bag again, later and as historical (the node's re-send at a birth): kept as first seen.
            assert record.add(bag(1, received_ms=T0_MS + 99_000, historical=True)) is False
        assert [e["event"] for e in logs] == ["fleet_duplicate"]
        assert record.bags() == [bag(1)]
        assert (record.duplicates, record.differing, record.count()) == (1, 0, 1)
    with FleetRecord(tmp_path / "fleet.sqlite", create=False) as again:  # survives closing
        assert again.bags() == [bag(1)]


def test_a_duplicate_with_other_dimensions_is_a_warning_and_the_first_is_kept(tmp_path: Path) -> None:
    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        record.add(bag(7))
        with capture_logs() as logs:
            assert record.add(bag(7, length_mm=1250.0)) is False
        (entry,) = logs
        assert entry["event"] == "fleet_duplicate_differs" and entry["log_level"] == "warning"
        assert (entry["sequence"], entry["journal"]) == (7, JOURNAL)
        assert entry["recorded"]["length_mm"] == 1200.0 and entry["received"]["length_mm"] == 1250.0
        assert record.bags()[0].length_mm == 1200.0
        assert (record.duplicates, record.differing) == (1, 1)


def test_the_key_is_group_node_journal_and_sequence(tmp_path: Path) -> None:
    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        others = [
            bag(1, group_id="b"),
            bag(1, edge_node_id="station-0"),
            bag(1, journal="J-2"),
            bag(2),
            bag(1),
        ]
        assert [record.add(b) for b in others] == [True] * 5
        keys = [b.key for b in record.bags()]
        assert keys == sorted(keys) and len(keys) == 5
        assert [b.key for b in record.bags(node=NODE)] == [
            ("b", NODE, JOURNAL, 1),
            (GROUP, NODE, "J-2", 1),
            (GROUP, NODE, JOURNAL, 1),
            (GROUP, NODE, JOURNAL, 2),
        ]
        assert [b.key for b in record.bags(group="b", node=NODE)] == [("b", NODE, JOURNAL, 1)]
        summary = [(s.group_id, s.edge_node_id, s.bags, s.journals, s.ok) for s in record.summary()]
        assert summary == [("b", NODE, 1, 1, 1), (GROUP, "station-0", 1, 1, 1), (GROUP, NODE, 3, 2, 3)]


def test_csv_export_has_a_header_and_one_row_per_bag(tmp_path: Path) -> None:
    with FleetRecord(tmp_path / "fleet.sqlite") as record:
        record.add(bag(2, historical=True))
        record.add(bag(1, status="rejected", reason="size_out_of_limits", length_mm=None, volume_l=None))
        out = io.StringIO()
        assert record.export_csv(out) == 2
    lines = out.getvalue().splitlines()
    assert lines[0] == ",".join(BAG_COLUMNS)
    rows = list(csv.DictReader(io.StringIO(out.getvalue())))
    assert [r["sequence"] for r in rows] == ["1", "2"]
    assert rows[0]["status"] == "rejected" and rows[0]["length_mm"] == "" and rows[0]["historical"] == "0"
    assert (
        rows[1]["height_mm"] == "300.25"
        and rows[1]["width_uncertainty_mm"] == ""
        and rows[1]["historical"] == "1"
    )
    assert rows[1]["finished_at"] == "2027-01-15T08:00:02.000+00:00"


def test_a_corrupt_file_is_a_clear_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "fleet.sqlite"
    path.write_bytes(b"this is not a database, just some text" * 200)
    with pytest.raises(
        FleetRecordError, match=r"fleet\.sqlite: not a usable fleet record \(file is not a database\)"
    ):
        FleetRecord(path)


def test_another_database_is_refused_not_added_to(tmp_path: Path) -> None:
    path = tmp_path / "journal.sqlite"
    db = sqlite3.connect(path)
    db.execute("CREATE TABLE results (sequence INTEGER PRIMARY KEY)")
    db.commit()
    db.close()
    with pytest.raises(
        FleetRecordError, match=r"journal\.sqlite: not a fleet record \(it holds the tables results\)"
    ):
        FleetRecord(path)
    db = sqlite3.connect(path)
    assert [r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")] == ["results"]
    db.close()


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "fleet.sqlite"
    FleetRecord(path).close()
    db = sqlite3.connect(path)
    db.execute("UPDATE meta SET value='9' WHERE key='schema'")
    db.commit()
    db.close()
    with pytest.raises(FleetRecordError, match="fleet record schema 9 is not the supported 1"):
        FleetRecord(path)


def test_a_missing_file_is_an_error_when_not_creating(tmp_path: Path) -> None:
    with pytest.raises(FleetRecordError, match=r"nothing\.sqlite: no fleet record here"):
        FleetRecord(tmp_path / "nothing.sqlite", create=False)
    assert not (tmp_path / "nothing.sqlite").exists()


def test_an_unwritable_directory_is_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(FleetRecordError, match=r"file/fleet\.sqlite: cannot open the fleet record"):
        FleetRecord(blocker / "fleet.sqlite")
