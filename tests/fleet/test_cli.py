"""`edge fleet ...`: one clear error line (exit 2) for bad input; export and status of a record."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog
from typer.testing import CliRunner

from edge.cli import app
from edge.fleet.cli import table_rows
from edge.fleet.host import FleetHost
from edge.fleet.record import FleetRecord
from tests.fleet.sparkplug_node import JOURNAL, NODE, FakeNode, report
from tests.fleet.test_record import bag

runner = CliRunner()


@pytest.fixture(autouse=True)
def _fresh_structlog() -> Iterator[None]:
    """Other tests (the CLI's root callback) leave structlog at warning; capture_logs needs info."""
    structlog.reset_defaults()
    yield
    structlog.reset_defaults()


def recorded(tmp_path: Path) -> Path:
    path = tmp_path / "fleet.sqlite"
    with FleetRecord(path) as record:
        for b in (bag(2), bag(1, edge_node_id="station-0"), bag(3, historical=True)):
            record.add(b)
    return path


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--broker", "http://x"], "error: --broker 'http://x': the scheme must be mqtt:// or mqtts://"),
        (["--broker", "mqtt://"], "error: --broker 'mqtt://': no host"),
        (
            ["--broker", "mqtts://h", "--ca", "/nonexistent/ca.pem"],
            "error: --broker: CA file '/nonexistent/ca.pem' does not exist",
        ),
        (
            ["--broker", "mqtt://h", "--host-id", "a/b"],
            "error: --host-id 'a/b' must be non-empty with no '/', '+', '#' or spaces",
        ),
        (
            ["--broker", "mqtt://h", "--password-file", "p"],
            "error: --password-file is given without --username",
        ),
        (
            ["--broker", "mqtt://h", "--username", "u", "--password-file", "/nonexistent/p"],
            "error: --password-file '/nonexistent/p': No such file or directory",
        ),
        (["--broker", "mqtt://h", "--once-idle", "0"], "error: --once-idle 0.0 must be more than 0 s"),
    ],
)
def test_watch_refuses_bad_input_with_one_line(args: list[str], message: str, tmp_path: Path) -> None:
    result = runner.invoke(app, ["fleet", "watch", "--db", str(tmp_path / "f.sqlite"), *args])
    assert result.exit_code == 2
    assert result.stderr.strip() == message
    assert not (tmp_path / "f.sqlite").exists()  # nothing was created for a command that did not run


def test_watch_refuses_an_unusable_db(tmp_path: Path) -> None:
    bad = tmp_path / "fleet.sqlite"
    bad.write_bytes(b"garbage" * 1000)
    result = runner.invoke(app, ["fleet", "watch", "--broker", "mqtt://127.0.0.1:1", "--db", str(bad)])
    assert result.exit_code == 2
    assert result.stderr.strip() == f"error: {bad}: not a usable fleet record (file is not a database)"


def test_export_csv_to_stdout_and_json_lines_to_a_file(tmp_path: Path) -> None:
    db = recorded(tmp_path)
    result = runner.invoke(app, ["fleet", "export", "--csv", "--db", str(db)])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(io.StringIO(result.stdout)))
    assert [(r["edge_node_id"], r["sequence"], r["historical"]) for r in rows] == [
        ("station-0", "1", "0"),
        (NODE, "2", "0"),
        (NODE, "3", "1"),
    ]
    out = tmp_path / "bags.jsonl"
    result = runner.invoke(
        app, ["fleet", "export", "--json", "--db", str(db), "--node", NODE, "-o", str(out)]
    )
    assert result.exit_code == 0 and result.stdout == ""
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(x["journal"], x["sequence"], x["historical"]) for x in lines] == [
        (JOURNAL, 2, False),
        (JOURNAL, 3, True),
    ]


def test_export_without_a_record_is_an_error_and_creates_none(tmp_path: Path) -> None:
    missing = tmp_path / "none.sqlite"
    result = runner.invoke(app, ["fleet", "export", "--db", str(missing)])
    assert result.exit_code == 2
    assert result.stderr.strip() == f"error: {missing}: no fleet record here (is --db right?)"
    assert not missing.exists()
    both = runner.invoke(app, ["fleet", "export", "--csv", "--json", "--db", str(missing)])
    assert both.exit_code == 2 and both.stderr.strip() == "error: --csv and --json are exclusive"


def test_status_summarises_the_record_per_node(tmp_path: Path) -> None:
    db = recorded(tmp_path)
    result = runner.invoke(app, ["fleet", "status", "--json", "--db", str(db)])
    assert result.exit_code == 0, result.output
    nodes = [json.loads(line) for line in result.stdout.splitlines()]
    assert [(n["edge_node_id"], n["bags"], n["historical"]) for n in nodes] == [
        ("station-0", 1, 0),
        (NODE, 2, 1),
    ]
    table = runner.invoke(app, ["fleet", "status", "--db", str(db)])
    assert table.exit_code == 0 and NODE in table.stdout


def test_the_table_rows_show_the_last_bag_and_a_latched_fault() -> None:
    host, node = FleetHost(), FakeNode()
    for msg in (node.nbirth(), node.bag(report(12)), node.status_change(fault_code=7, fault_text="estop")):
        host.handle(msg[0], msg[1], 1_800_000_013_000)
    (cells,) = table_rows(host.snapshot(1_800_000_013_000))
    assert cells == [
        "plant",
        NODE,
        "yes",
        "Execute",
        "Production",
        "12 ok 1200×650×300",
        "1",
        "1.0",
        "0",
        "0",
        "1 (7 estop)",
    ]
