"""`edge bench modbus`'s figures (`edge.controller.bench.read_latency`) and its bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from edge.cli import app
from edge.controller.bench import MIN_READS_FOR_P99, read_latency


def test_reads_in_the_measuring_windows_are_counted_apart() -> None:
    samples = [(float(t), 1.0) for t in range(300)] + [(100.5, 9.0), (200.5, 7.0)]
    out = read_latency(samples, windows=[(100.0, 101.0), (200.0, 200.9)])
    assert out["reads"] == 302
    assert out["reads_while_measuring"] == 5  # 100, 100.5, 101 (the ends count), 200 and 200.5
    assert out["max_ms_while_measuring"] == 9.0
    assert out["max_ms"] == 9.0
    assert out["p50_ms"] == 1.0


def test_a_p99_of_too_few_reads_is_null_and_says_why() -> None:
    n = MIN_READS_FOR_P99 - 1
    out = read_latency([(float(t), float(t)) for t in range(n)], windows=[(0.0, 10.0)])
    assert out["p99_ms"] is None and out["p99_ms_while_measuring"] is None
    assert out["max_ms"] == float(n - 1)  # the largest read is still reported
    assert f"{n} reads: too few for a p99" in out["p99_note"]
    assert "11 reads while measuring: too few" in out["p99_note"]


def test_enough_reads_give_a_p99_below_the_largest_ones() -> None:
    n = MIN_READS_FOR_P99
    lat = [float(i) for i in range(n)]  # 0 … n-1 ms
    out = read_latency([(float(i), ms) for i, ms in enumerate(lat)], windows=[(-1.0, float(n))])
    assert out["reads_while_measuring"] == n
    assert out["p99_ms"] == out["p99_ms_while_measuring"] == sorted(lat)[round(0.99 * (n - 1))]
    assert out["p99_ms"] < out["max_ms"] - 1.0  # two reads lie above it
    assert "p99_note" not in out


def test_no_reads_at_all_are_reported_not_raised() -> None:
    out = read_latency([], windows=[])
    assert out["reads"] == 0 and out["max_ms"] is None and out["p99_ms"] is None
    assert "0 reads: too few" in out["p99_note"]


def test_bad_arguments_are_named_without_a_traceback() -> None:
    runner = CliRunner()
    for args, words in (
        (["--bags", "0"], "--bags must be >= 1"),
        (["--interval-ms", "0"], "--interval-ms > 0"),
        (["--worker", "fork"], "--worker 'fork'"),
    ):
        r = runner.invoke(app, ["bench", "modbus", *args, "--json"])
        assert r.exit_code != 0, args
        assert words in r.output, (args, r.output)
        assert "Traceback" not in r.output
        assert r.exception is None or isinstance(r.exception, SystemExit)


def test_one_bag_through_the_station_while_a_second_process_polls(tmp_path: Path) -> None:
    """The whole bench, short: a real station (process worker, time scale 0) and a real Modbus reader
    in its own process.  Run in a subprocess, as the command is: it sets the heap as `edge run` does."""
    r = subprocess.run(
        [sys.executable, "-m", "edge", "bench", "modbus", "--bags", "1",
         "--interval-ms", "2", "--json"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["bags"] == 1 and out["read_errors"] == 0
    assert out["machine"]["cores"] >= 1 and out["machine"]["arch"]
    assert out["reads"] > 0 and out["reads_while_measuring"] > 0
    assert out["reads_while_measuring"] <= out["reads"]
    assert 0 < out["p50_ms"] <= out["max_ms"]
    assert out["measure_ms_median"] > out["measure_ms_after_last_view_median"] > 0
    if out["reads_while_measuring"] < MIN_READS_FOR_P99:
        assert out["p99_ms_while_measuring"] is None and "while measuring" in out["p99_note"]
