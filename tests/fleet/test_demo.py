"""`make demo`'s fleet part: `edge run --sim --fleet` runs a Mosquitto and the primary host beside
the simulated station, and the host records the run's results."""

from __future__ import annotations

import csv
import io
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from edge.fleet.mosquitto import free_port
from tests.fleet.conftest import require_mosquitto

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def test_the_demo_records_every_result_in_the_fleet(
    tmp_path: Path, seed_shelf: Callable[[Path], None]
) -> None:
    require_mosquitto()
    state = tmp_path / "demo"
    seed_shelf(state)
    run = subprocess.run(
        [sys.executable, "-m", "edge", "run", "--sim", "--bags", "2", "--time-scale", "0", "--fleet",
         "--state-dir", str(state), "--modbus-port", str(free_port()), "--opcua-port", str(free_port())],
        capture_output=True, text=True, timeout=220,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert "fleet: the primary host recorded 2 new results for this run's 2" in run.stdout
    export = subprocess.run(
        [sys.executable, "-m", "edge", "fleet", "export", "--db", str(state / "fleet.sqlite")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    rows = list(csv.DictReader(io.StringIO(export.stdout)))
    assert [int(r["sequence"]) for r in rows] == [1, 2]


def test_fleet_is_for_the_simulated_station() -> None:
    run = subprocess.run(
        [sys.executable, "-m", "edge", "run", "--fleet"], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 2
    assert "--fleet is for the simulated station; add --sim" in run.stderr
