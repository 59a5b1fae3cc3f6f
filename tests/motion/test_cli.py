"""`edge motion demo` and `edge safety codes`."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog
from typer.testing import CliRunner

from edge.cli import app

runner = CliRunner()


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    # the demo configures logging onto the runner's stream, which is closed once the command returns
    yield
    structlog.reset_defaults()


def test_motion_demo_visits_every_capture_angle() -> None:
    result = runner.invoke(app, ["motion", "demo"])
    assert result.exit_code == 0, result.output
    lines = [ln for ln in result.stdout.splitlines() if ln.startswith(("homed", "in position", "parked"))]
    assert [ln.split()[0] for ln in lines] == ["homed", "in", "in", "in", "parked"]
    for line, target in zip(lines[1:4], ("-60", "0", "60"), strict=True):
        assert f"(target {target} deg, settled)" in line
        assert abs(float(line.split()[4]) - float(target)) <= 0.2


def test_motion_demo_refuses_bad_input(tmp_path: Path) -> None:
    result = runner.invoke(app, ["motion", "demo", "--time-scale", "-1"])
    assert result.exit_code == 2
    assert "error: --time-scale -1.0: must be a number >= 0" in result.stderr
    cfg = tmp_path / "plc.toml"
    cfg.write_text(
        '[motion]\ndriver = "plc-axis"\n[motion.plc_axis]\nhost = "192.0.2.10"\n', encoding="utf-8"
    )
    result = runner.invoke(app, ["motion", "demo", "--config", str(cfg)])
    assert result.exit_code == 2
    assert "motion demo runs the simulated rig only; the config says driver = 'plc-axis'" in result.stderr


def test_safety_codes_lists_every_code() -> None:
    result = runner.invoke(app, ["safety", "codes"])
    assert result.exit_code == 0
    assert " 102  GUARD_OPEN             the guard is open" in result.stdout.splitlines()
    text = "the state directory's disk is below [journal] min_free_mb: no bag is taken"
    full = f" 301  STATE_DIR_FULL         {text}"
    assert full in result.stdout.splitlines()
    assert len(result.stdout.splitlines()) == 14
