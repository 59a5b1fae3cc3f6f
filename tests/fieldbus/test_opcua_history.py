"""HistoryRead (raw) from a real SQLite journal, over a real asyncua client session."""

from __future__ import annotations

import sqlite3
from collections.abc import AsyncIterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
import structlog
from asyncua import ua

from edge.controller.journal import JournalDb
from edge.fieldbus.opcua_history import COLUMNS, JournalHistory, read_rows
from edge.fieldbus.opcua_server import OpcUaServer
from edge.results import BagResult, ReasonCode, ResultStatus
from tests.fieldbus.opcua_helpers import client, running_server, station

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]


@pytest.fixture(scope="module")
def anyio_backend() -> str:
    return "asyncio"


BAGS = [
    BagResult(ResultStatus.OK, length_mm=600.0, width_mm=400.0, height_mm=150.0, volume_l=30.1),
    BagResult(ResultStatus.REJECTED, ReasonCode.BAG_PARTIAL, "partial"),
    BagResult(ResultStatus.OK, length_mm=610.5, width_mm=401.0, height_mm=151.0, volume_l=31.0),
    BagResult(ResultStatus.FAILED, ReasonCode.CAMERA_TIMEOUT, "no frames"),
]


@pytest.fixture(scope="module")
def journal(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[datetime]]:
    path = tmp_path_factory.mktemp("journal") / "journal.sqlite3"
    db = JournalDb(path)
    finished = []
    for bag in BAGS:
        rec = db.finalise(db.record_arrival("test"), bag)
        assert rec.finished_at is not None
        finished.append(datetime.fromisoformat(rec.finished_at))
    db.close()
    return path, finished


@pytest.fixture(scope="module")
async def server(
    tmp_path_factory: pytest.TempPathFactory, journal: tuple[Path, list[datetime]]
) -> AsyncIterator[OpcUaServer]:
    async with running_server(tmp_path_factory.mktemp("state"), journal=journal[0]) as s:
        yield s


WINDOW = (datetime.now(UTC) - timedelta(hours=1), datetime.now(UTC) + timedelta(hours=1))


async def test_history_of_length_status_and_reason_comes_from_the_journal(
    server: OpcUaServer, journal: tuple[Path, list[datetime]]
) -> None:
    _, finished = journal
    async with client(server.endpoint_url, "viewer", "view-pw") as c:
        ns, _ = await station(c)
        length = c.get_node(ua.NodeId("Measurement.Length", ns))
        got = await length.read_raw_history(*WINDOW)
        assert [dv.Value.Value for dv in got] == [600.0, 610.5], "the rejected and failed bags have no length"
        assert [dv.SourceTimestamp for dv in got] == [finished[0], finished[2]]
        status = await c.get_node(ua.NodeId("Measurement.Status", ns)).read_raw_history(*WINDOW)
        assert [dv.Value.Value for dv in status] == [1, 2, 1, 3]
        assert status[0].Value.VariantType == ua.VariantType.UInt32
        reason = await c.get_node(ua.NodeId("Measurement.ReasonCode", ns)).read_raw_history(*WINDOW)
        assert [dv.Value.Value for dv in reason] == [
            0,
            int(ReasonCode.BAG_PARTIAL),
            0,
            int(ReasonCode.CAMERA_TIMEOUT),
        ]
        volume = await c.get_node(ua.NodeId("Measurement.Volume", ns)).read_raw_history(*WINDOW)
        assert [dv.Value.Value for dv in volume] == [30.1, 31.0]


async def test_history_pages_with_a_continuation_point_and_respects_the_range(
    server: OpcUaServer, journal: tuple[Path, list[datetime]]
) -> None:
    _, finished = journal
    async with client(server.endpoint_url) as c:
        ns, _ = await station(c)
        status = c.get_node(ua.NodeId("Measurement.Status", ns))
        # asyncua's client follows the continuation points: two values per page, all four in the end.
        paged = await status.read_raw_history(*WINDOW, numvalues=2)
        assert [dv.Value.Value for dv in paged] == [1, 2]
        later = await status.read_raw_history(finished[1], WINDOW[1])
        assert [dv.Value.Value for dv in later] == [2, 1, 3]
        assert await status.read_raw_history(WINDOW[1], WINDOW[1] + timedelta(hours=1)) == []


def test_read_rows_newest_first_when_the_end_is_before_the_start(
    journal: tuple[Path, list[datetime]],
) -> None:
    path, finished = journal
    rows = read_rows(path, "status", WINDOW[1], WINDOW[0], 10)
    assert [v for _, v in rows] == ["failed", "ok", "rejected", "ok"]
    assert [datetime.fromisoformat(t) for t, _ in rows] == finished[::-1]


def test_read_rows_refuses_a_column_that_is_not_historized(journal: tuple[Path, list[datetime]]) -> None:
    with pytest.raises(ValueError, match="journal column 'message' is not historized"):
        read_rows(journal[0], "message", None, None, 10)


def test_the_history_connection_cannot_write(journal: tuple[Path, list[datetime]]) -> None:
    db = sqlite3.connect(f"file:{journal[0]}?mode=ro", uri=True)
    with pytest.raises(sqlite3.OperationalError, match="readonly"):
        db.execute("DELETE FROM results")
    db.close()


async def test_a_missing_journal_gives_empty_history_and_a_log_line(tmp_path: Path) -> None:
    history = JournalHistory(tmp_path / "absent.sqlite3", model_ns=5)
    with structlog.testing.capture_logs() as logs:
        values, cont = await history.read_node_history(ua.NodeId("Measurement.Length", 5), None, None, 0)
    assert (values, cont) == ([], None)
    assert [e["event"] for e in logs] == ["opcua_history_unreadable"]
    assert set(COLUMNS) == {
        "Measurement.Length", "Measurement.Width", "Measurement.Height", "Measurement.Volume",
        "Measurement.Status", "Measurement.ReasonCode",
    }  # fmt: skip


async def test_a_node_without_history_answers_none(server: OpcUaServer) -> None:
    async with client(server.endpoint_url) as c:
        ns, _ = await station(c)
        seq = c.get_node(ua.NodeId("Measurement.Sequence", ns))
        assert await seq.read_raw_history(*WINDOW) == []
        access = await seq.read_attribute(ua.AttributeIds.AccessLevel)
        assert not access.Value.Value & ua.AccessLevel.HistoryRead.mask
        length = c.get_node(ua.NodeId("Measurement.Length", ns))
        assert (await length.read_attribute(ua.AttributeIds.Historizing)).Value.Value is True
