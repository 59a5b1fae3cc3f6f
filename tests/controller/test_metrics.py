"""The Prometheus endpoint: off by default, and on, scraped over HTTP from a running sim station."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest

from edge.config import StationConfig
from edge.controller.sim_station import SimulatedStation

pytestmark = pytest.mark.anyio


def _value(text: str, name: str) -> float:
    """The sample ``name`` (with its labels, as exposed) in a scrape; 0 when absent."""
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    return 0.0


def _scrape(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        assert r.status == 200
        return str(r.read().decode())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_the_scraped_figures_move_with_the_bags(tmp_path: Path) -> None:
    cfg = StationConfig.model_validate(
        {"metrics": {"enabled": True, "port": 0, "update_s": 0.05}, "sim": {"cut_fraction": 0.0}}
    )
    sim = SimulatedStation(
        cfg, bags=3, seed=3, time_scale=0.0, modbus_port=_free_port(), opcua_port=_free_port(),
        state_dir=tmp_path,
    )  # fmt: skip
    scrapes: list[str] = []

    async def watch() -> None:
        while True:
            station = getattr(sim, "station", None)
            if station is not None and station.metrics is not None:
                scrapes.append(await asyncio.to_thread(_scrape, station.metrics.port))
            await asyncio.sleep(0.2)

    async def last_scrape() -> None:
        await asyncio.sleep(0.2)  # one more update of the figures after the last bag
        assert sim.station.metrics is not None
        scrapes.append(await asyncio.to_thread(_scrape, sim.station.metrics.port))

    watcher = asyncio.ensure_future(watch())
    try:
        summary = await sim.run(on_done=last_scrape)
    finally:
        watcher.cancel()
    assert len(summary.rows) == 3
    first, last = scrapes[0], scrapes[-1]
    done = [sum(_value(s, f'edge_bags_total{{status="{k}"}}') for k in ("ok", "rejected", "failed")) for s in
            scrapes]  # fmt: skip
    assert done[0] < 3 and done[-1] == 3 and done == sorted(done)  # they moved with the bags
    ok = sum(1 for r in summary.rows if r.status == "ok")
    assert _value(last, 'edge_bags_total{status="ok"}') == ok
    assert _value(last, "edge_cycle_seconds_count") == 3
    assert _value(last, "edge_cycle_seconds_sum") == pytest.approx(
        sum(r.cycle_s for r in summary.rows), abs=0.1
    )
    assert _value(last, 'edge_pipeline_stage_seconds_count{stage="fuse"}') >= ok
    assert _value(last, 'edge_fieldbus_sessions{bus="modbus"}') >= 1  # the simulated PLC
    assert 'edge_fieldbus_sessions{bus="opcua"}' in last
    assert "edge_loop_lag_seconds " in last and "process_resident_memory_bytes " in last
    assert _value(first, "edge_cycle_seconds_count") <= _value(last, "edge_cycle_seconds_count")
    assert _value(last, "edge_fault_latched_code") == 0


def test_off_by_default_and_prometheus_client_is_not_imported(tmp_path: Path) -> None:
    assert StationConfig().metrics.enabled is False
    assert StationConfig().metrics.bind_host == "127.0.0.1"
    code = (
        "import sys, asyncio\n"
        "from edge.config import StationConfig\n"
        "from edge.controller.sim_station import SimulatedStation\n"
        "import edge.controller.station, edge.controller.metrics\n"
        "print('prometheus_client' in sys.modules)\n"
    )
    env = {"PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path, env=env
    )
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"port": 70000}, "metrics.port"),
        ({"bind_host": ""}, "metrics.bind_host"),
        ({"update_s": 0}, "metrics.update_s"),
        ({"enable": True}, "metrics.enable"),
    ],
)
def test_bad_metrics_settings_are_named(section: dict[str, object], message: str) -> None:
    from edge.config import config_from_dict
    from edge.errors import EdgeError

    with pytest.raises(EdgeError, match=message.replace(".", r"\.")):
        config_from_dict({"metrics": section})


async def test_a_port_in_use_is_logged_and_the_station_goes_on_without_metrics() -> None:
    from structlog.testing import capture_logs

    from edge.controller.config import MetricsSection
    from edge.controller.metrics import serve_metrics

    class Idle:  # the figures a station shows before its first bag
        cycle = type("C", (), {"counters": {}, "reports": []})()
        supervisor = type("S", (), {"interlock": type("I", (), {"latched": None})()})()
        loop_lag = type("L", (), {"status": staticmethod(lambda: {"lag_ms": 0.0, "stalls": 0})})()
        fieldbus = type("F", (), {"endpoints": ()})()

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with capture_logs() as logs:
            got = serve_metrics(Idle(), MetricsSection(enabled=True, port=port))
    assert got is None
    (entry,) = [e for e in logs if e["event"] == "metrics_unavailable"]
    assert entry["bind"] == f"127.0.0.1:{port}" and entry["log_level"] == "error"


class _Fake:
    """A scripted station: the attributes `StationMetrics.update` reads, set by the test."""

    def __init__(self) -> None:
        from types import SimpleNamespace

        self.cycle = SimpleNamespace(counters={}, reports=[])
        self.supervisor = SimpleNamespace(interlock=SimpleNamespace(latched=None))
        self.lag = {"lag_ms": 0.0, "stalls": 0}
        self.loop_lag = SimpleNamespace(status=lambda: dict(self.lag))
        self.modbus = SimpleNamespace(connection_count=0)
        self.fieldbus = SimpleNamespace(endpoints=(self.modbus,))


def test_a_fault_counts_once_per_latch_and_sessions_and_stalls_follow_the_station() -> None:
    from prometheus_client import generate_latest

    from edge.controller.metrics import StationMetrics
    from edge.faults import FaultCode
    from edge.safety.interlock import LatchedFault

    st = _Fake()
    m = StationMetrics(st)
    scrape = lambda: generate_latest(m.registry).decode()  # noqa: E731
    m.update()
    assert _value(scrape(), "edge_fault_latched_code") == 0
    st.supervisor.interlock.latched = LatchedFault(FaultCode.AXIS_STALL, "rail: stalled", 1.0)
    st.modbus.connection_count = 2
    st.lag = {"lag_ms": 35.0, "stalls": 3}
    for _ in range(3):  # still the same latch: counted once
        m.update()
    text = scrape()
    stall = f'edge_faults_total{{code="{int(FaultCode.AXIS_STALL)}",fault="AXIS_STALL"}}'
    assert _value(text, stall) == 1
    assert _value(text, "edge_fault_latched_code") == int(FaultCode.AXIS_STALL)
    assert _value(text, 'edge_fieldbus_sessions{bus="modbus"}') == 2
    assert _value(text, "edge_loop_lag_seconds") == pytest.approx(0.035)
    assert _value(text, "edge_loop_stalls_total") == 3
    st.supervisor.interlock.latched = None  # reset
    m.update()
    st.supervisor.interlock.latched = LatchedFault(FaultCode.AXIS_STALL, "rail: stalled again", 9.0)
    m.update()
    assert _value(scrape(), stall) == 2
    assert 'bus="opcua"' not in scrape()  # no OPC UA server on this station: no figure for it
