"""The simulated station's PLC (`LinePlc`) when the Modbus server drops it and is gone a while:
it reconnects with back-off, and its failure line is written a bounded number of times."""

from __future__ import annotations

import asyncio
import socket

import pytest
from structlog.testing import capture_logs

from edge.clock import MonotonicClock
from edge.config import StationConfig
from edge.controller.sim_plant import LinePlc
from edge.fieldbus.config import ModbusSection
from edge.fieldbus.modbus_server import ModbusServer
from edge.safety.signals import SignalTable
from edge.safety.sim import SimulatedPlantIO

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(60)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _plc(port: int, cfg: StationConfig) -> LinePlc:
    clock = MonotonicClock()
    plant = SimulatedPlantIO(cfg.safety, SignalTable(), clock=clock)
    return LinePlc("127.0.0.1", port, cfg=cfg, clock=clock, plant=plant)


async def _serve(port: int, idle_timeout_s: float = 60.0) -> ModbusServer:
    server = ModbusServer(ModbusSection(port=port, idle_timeout_s=idle_timeout_s))
    await server.start(lambda event: None)
    return server


async def test_a_dropped_sim_plc_reconnects_with_backoff_and_logs_boundedly() -> None:
    port = _free_port()
    cfg = StationConfig.model_validate({"sim": {"plc_poll_s": 0.02}})
    server = await _serve(port)
    plc = _plc(port, cfg)
    await plc.start()
    try:
        with capture_logs() as logs:
            await asyncio.sleep(0.3)
            await server.aclose()  # the server drops the PLC, then is unreachable for 3 s
            await asyncio.sleep(3.0)
            failed = [e for e in logs if e["event"] == "sim_plc_poll_failed"]
            # 150 scans at 20 ms would have failed meanwhile; the first line, then one per 10 s.
            assert len(failed) == 1, failed
            server = await _serve(port)
            for _ in range(200):  # back-off is at most 5 s
                if server.connection_count:
                    break
                await asyncio.sleep(0.05)
            assert server.connection_count == 1
            before = plc.heartbeat
            await asyncio.sleep(0.3)
            assert plc.heartbeat > before  # scanning again
        reconnected = [e for e in logs if e["event"] == "sim_plc_reconnected"]
        assert len(reconnected) == 1 and reconnected[0]["failures_not_logged"] >= 1
        assert plc.reconnects == 1
    finally:
        await plc.aclose()
        await server.aclose()


async def test_a_sim_plc_dropped_for_idleness_comes_back_at_once() -> None:
    """The issue's case: the server drops the PLC for silence (here the PLC is made silent by a long
    scan period), and the PLC's next scan reconnects instead of failing forever."""
    port = _free_port()
    cfg = StationConfig.model_validate({"sim": {"plc_poll_s": 0.4}})
    server = await _serve(port, idle_timeout_s=0.2)
    plc = _plc(port, cfg)
    await plc.start()
    try:
        with capture_logs() as logs:
            await asyncio.sleep(3.5)
        assert plc.reconnects >= 1
        # Dropped several times in 3.5 s, yet one line each: the limiter outlives a reconnect.
        assert sum(e["event"] == "sim_plc_poll_failed" for e in logs) == 1
        assert sum(e["event"] == "sim_plc_reconnected" for e in logs) == 1
        assert plc.heartbeat >= 3
    finally:
        await plc.aclose()
        await server.aclose()


async def test_going_offline_waits_for_the_scan_under_way_then_drops_the_link() -> None:
    """A planned outage (`--faults plc-disconnect`) closes the PLC's link between scans: a request
    of ours cut off mid-way would be logged by pymodbus as an error, with a dump of its frames."""
    port = _free_port()
    cfg = StationConfig.model_validate({"sim": {"plc_poll_s": 0.02}})
    server = await _serve(port)
    plc = _plc(port, cfg)
    order: list[str] = []
    in_scan, release = asyncio.Event(), asyncio.Event()
    original = plc.poll_once

    async def slow_scan() -> None:  # a scan whose requests take their time
        in_scan.set()
        await release.wait()
        await original()
        order.append("scan done")

    plc.poll_once = slow_scan  # type: ignore[method-assign]
    await plc.start()
    try:
        await asyncio.wait_for(in_scan.wait(), 5)
        client = plc._client
        real_close = client.close

        def close() -> None:
            order.append("closed")
            real_close()

        client.close = close
        offline = asyncio.ensure_future(plc.go_offline(0.1))
        await asyncio.sleep(0.2)
        assert order == [] and not offline.done()  # the scan under way keeps the link
        release.set()
        await asyncio.wait_for(offline, 10)
        assert order[:2] == ["scan done", "closed"]
        assert plc.online and plc._client is not client  # back, on a new connection
        before = plc.heartbeat
        await asyncio.sleep(0.3)
        assert plc.heartbeat > before  # and scanning
    finally:
        await plc.aclose()
        await server.aclose()
