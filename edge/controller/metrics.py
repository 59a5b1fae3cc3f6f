"""The station's Prometheus endpoint (``[metrics]``, off by default): bags, cycle and pipeline stage
times, fieldbus sessions, faults and the event loop's lag, over HTTP at ``/metrics``.

`prometheus_client` is imported only when the endpoint is on (the station's memory budget is
tight; docs/station.md has the figure).  Its HTTP server runs in a thread of its own and only reads
the registry; the figures are copied from the station on the event loop every ``update_s``
(`StationMetrics.update`), so no station state is ever read from another thread.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

from edge.controller.config import MetricsSection
from edge.fieldbus.threaded import unwrap
from edge.log import get_logger

log = get_logger("metrics")

#: Cycle time, arrival to journal (station clock), in seconds.
CYCLE_BUCKETS_S = (2.0, 5.0, 8.0, 10.0, 12.0, 14.0, 16.0, 20.0, 25.0, 30.0, 45.0, 60.0, 120.0)
#: One pipeline stage of one bag, in seconds.
STAGE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BAG_STATUSES = ("ok", "rejected", "failed")


class StationMetrics:
    """The station's figures as Prometheus metrics, in a registry of their own."""

    def __init__(self, station: Any) -> None:
        from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
        from prometheus_client.process_collector import ProcessCollector

        self.station = station
        self.registry = CollectorRegistry()
        r = self.registry
        ProcessCollector(registry=r)  # process_resident_memory_bytes, CPU seconds, open files
        self.bags = Counter("edge_bags", "Bags final in the journal, by status", ["status"], registry=r)
        for s in BAG_STATUSES:
            self.bags.labels(s)
        self.cycle = Histogram(
            "edge_cycle_seconds", "Cycle time, arrival to result (station clock)", buckets=CYCLE_BUCKETS_S,
            registry=r,
        )  # fmt: skip
        self.stage = Histogram(
            "edge_pipeline_stage_seconds", "Time of each measurement pipeline stage per bag", ["stage"],
            buckets=STAGE_BUCKETS_S, registry=r,
        )  # fmt: skip
        self.sessions = Gauge("edge_fieldbus_sessions", "Open client sessions, by bus", ["bus"], registry=r)
        self.faults = Counter("edge_faults", "Faults latched, by code", ["code", "fault"], registry=r)
        self.latched = Gauge("edge_fault_latched_code", "The latched fault's code (0: none)", registry=r)
        self.loop_lag = Gauge(
            "edge_loop_lag_seconds", "The event loop's worst lag over the last minute", registry=r
        )
        self.loop_stalls = Counter(
            "edge_loop_stalls", "Event loop wakeups later than [cycle] loop_stall_ms", registry=r
        )
        self._counted: dict[str, int] = dict.fromkeys(BAG_STATUSES, 0)
        self._last_report_s = 0.0
        self._last_fault: int | None = None
        self._stalls = 0

    def update(self) -> None:
        """Copy the station's figures into the metrics (on the event loop)."""
        st = self.station
        counters = st.cycle.counters
        for s in BAG_STATUSES:
            new = int(counters.get(s, 0)) - self._counted[s]
            if new > 0:
                self.bags.labels(s).inc(new)
                self._counted[s] += new
        for report in [r for r in st.cycle.reports if r.real_wall_start > self._last_report_s]:
            self._last_report_s = report.real_wall_start
            if report.result is not None and report.result.cycle_time_ms is not None:
                self.cycle.observe(report.result.cycle_time_ms / 1000.0)
            for stage, ms in report.timings_ms.items():
                if stage != "total":
                    self.stage.labels(stage).observe(ms / 1000.0)
        self._update_buses()
        latched = st.supervisor.interlock.latched
        code = None if latched is None else int(latched.code)
        if latched is not None and code != self._last_fault:
            self.faults.labels(str(code), latched.code.name).inc()
        self._last_fault = code
        self.latched.set(code or 0)
        lag = st.loop_lag.status()
        self.loop_lag.set(lag["lag_ms"] / 1000.0)
        if lag["stalls"] > self._stalls:
            self.loop_stalls.inc(lag["stalls"] - self._stalls)
            self._stalls = lag["stalls"]

    def _update_buses(self) -> None:
        modbus = opcua = None
        for ep in getattr(self.station.fieldbus, "endpoints", ()):
            if hasattr(ep, "connection_count"):
                modbus = (modbus or 0) + int(ep.connection_count)
            elif callable(count := getattr(unwrap(ep), "session_count", None)):  # OPC UA, wherever it runs
                opcua = int(count())
        for bus, count in (("modbus", modbus), ("opcua", opcua)):
            if count is not None:
                self.sessions.labels(bus).set(count)


class MetricsEndpoint:
    """The HTTP endpoint and the task that keeps the figures current; `close` stops both."""

    def __init__(self, metrics: StationMetrics, server: Any, thread: Any, update_s: float) -> None:
        self.metrics, self._server, self._thread = metrics, server, thread
        self.port = int(server.server_port)
        self._task = asyncio.ensure_future(self._run(update_s))
        self._task.set_name("station metrics")

    def __repr__(self) -> str:
        return f"<MetricsEndpoint :{self.port}>"

    async def _run(self, update_s: float) -> None:
        while True:
            try:
                self.metrics.update()
            except Exception as exc:  # the figures are a convenience: never a station fault
                log.error("metrics_update_failed", error=f"{type(exc).__name__}: {exc}")
            await asyncio.sleep(update_s)

    async def aclose(self) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        await asyncio.to_thread(self._server.shutdown)
        self._server.server_close()


def serve_metrics(station: Any, section: MetricsSection) -> MetricsEndpoint | None:
    """Start the endpoint (``None`` when ``[metrics]`` is off, or when its port cannot be bound:
    logged, and the station measures on without it)."""
    if not section.enabled:
        return None
    from prometheus_client import start_http_server

    metrics = StationMetrics(station)
    metrics.update()
    try:
        server, thread = start_http_server(section.port, addr=section.bind_host, registry=metrics.registry)
    except OSError as exc:
        log.error(
            "metrics_unavailable", bind=f"{section.bind_host}:{section.port}", error=str(exc),
            fix="free the port, or set [metrics] port",
        )  # fmt: skip
        return None
    endpoint = MetricsEndpoint(metrics, server, thread, section.update_s)
    log.info("metrics_listening", url=f"http://{section.bind_host}:{endpoint.port}/metrics")
    return endpoint


__all__ = ["MetricsEndpoint", "StationMetrics", "serve_metrics"]
