"""`edge bench soak --storms`: its config writing, its figures read from a journal, and its bad input.
The phases themselves run the station for minutes in real time: they are a benchmark
(docs/benchmarks.md); tests/controller/test_external_plc.py runs the same PLC through the same faults."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.config import load_config
from edge.controller.bench_storms import Phase, bench_storms, write_config
from edge.controller.journal import JournalDb
from edge.errors import EdgeError
from edge.results import BagResult, ReasonCode, ResultStatus


def test_the_phase_config_is_the_base_with_the_overrides(tmp_path: Path) -> None:
    base = tmp_path / "base.toml"
    base.write_text(
        '[station]\nname = "line-3"\n[journal]\nmin_free_mb = 10\n'
        '[modbus]\nallow_clients = ["127.0.0.1/32"]\n[motion.sim]\nseed = 4\n',
        encoding="utf-8",
    )
    out = write_config(base, tmp_path / "phase.toml", {"journal": {"min_free_mb": 900}})
    data = tomllib.loads(out.read_text(encoding="utf-8"))
    assert data["station"]["name"] == "line-3"
    assert data["journal"]["min_free_mb"] == 900
    assert data["modbus"]["allow_clients"] == ["127.0.0.1/32"]
    assert data["motion"]["sim"]["seed"] == 4
    cfg = load_config(out)  # a config the station takes
    assert cfg.journal.min_free_mb == 900 and cfg.station.name == "line-3"
    assert (
        load_config(write_config(None, tmp_path / "d.toml", {})).station.name
        == load_config(None).station.name
    )


def test_figures_count_lost_duplicated_unacked_and_phantom_cycles(tmp_path: Path) -> None:
    ph = Phase("kill", tmp_path, tmp_path / "c.toml", bags=3, journal_file="journal.sqlite3")
    ph.state.mkdir()
    db = JournalDb(ph.state / "journal.sqlite3")
    for _ in range(4):
        db.record_arrival("modbus")
    for seq in (1, 2, 3):
        db.finalise(seq, BagResult(ResultStatus.FAILED, ReasonCode.ABORTED, "killed"))
    db.mark_acked(1)
    db.mark_acked(2)
    db.close()
    ph.line.counts.delivered = 3
    ph.line.plc.received.extend({"sequence": s} for s in (1, 2, 2))  # 2 taken twice as new; 3 never
    ph.line.plc.read_ms = [(1.0, 0.5), (2.0, 40.0), (3.0, 0.7)]
    ph.started, ph.down = 0.5, [[1.5, 2.5]]  # the 40 ms read was while the station restarted
    fig = ph.figures(0)
    assert fig["lost"] == 2  # 4 never final, 3 final but never taken
    assert fig["duplicated"] == 1
    assert fig["unacknowledged"] == 2  # 3 and 4
    assert fig["phantom_cycles"] == 1  # 4 records for 3 bags delivered
    assert fig["modbus_reads"] == 2 and fig["modbus_max_ms"] == 0.7
    assert fig["outcomes"] == {"failed/aborted": 3, "None/-": 1}
    assert fig["passed"] is False


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"bags": 3}, "--bags 3: the storms need at least 4 bags a phase"),
        ({"bags": 4, "phases": ("kill", "flood")}, "unknown storm phase 'flood'; the phases are kill, disk"),
    ],
)
def test_bad_storm_arguments_are_named(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(EdgeError, match=message):
        bench_storms(None, **kwargs)  # type: ignore[arg-type]


def test_the_command_names_bad_input_without_a_traceback(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["bench", "soak", "--storms", "flood", "--bags", "4"])
    assert res.exit_code == 2 and "error: unknown storm phase 'flood'" in res.output
    assert "Traceback" not in res.output
    bad = tmp_path / "bad.toml"
    bad.write_text("[journal\n", encoding="utf-8")
    res = CliRunner().invoke(app, ["bench", "soak", "--storms", "disk", "-c", str(bad)])
    assert res.exit_code == 2 and "error:" in res.output and "Traceback" not in res.output
