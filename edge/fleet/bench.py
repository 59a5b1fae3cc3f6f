"""`edge bench fleet`: N stations' edge nodes, one Mosquitto, one primary host.

The stations are the real edge-node code (`SparkplugEdgeNode` over a real SQLite `Journal`, via the
station's own `JournalResults`), without the rig, the camera and the measurement: N of them run as
tasks in one child process, each journalling a synthetic result every ``1/rate`` seconds (starts
staggered) and changing its status with it, as a station does at the end of a cycle.  The host is
the real `FleetWatch` in this process, recording into a real `FleetRecord`.

Reported: result-to-host latency (from the moment the journal made the result final, as the bag's
``Bag/Finished At`` says, to the host receiving it; one clock, one machine), messages per second
through the broker as the host received them, the child's CPU per station, and lost/duplicated
against the journals.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import resource
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edge.errors import EdgeError
from edge.fleet.config import SparkplugSection, parse_broker, sparkplug_settings
from edge.fleet.host import FleetBag
from edge.fleet.mosquitto import Mosquitto
from edge.fleet.record import FleetRecord
from edge.fleet.watch import FleetWatch
from edge.log import get_logger

log = get_logger("fleet.bench")

HOST_ID = "bench-host"


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return round(s[min(len(s) - 1, round(q / 100 * (len(s) - 1)))], 2)


async def _open_stations(broker_url: str, workdir: str, count: int) -> tuple[list[Any], list[Any]]:
    """``count`` edge nodes, each over its own journal, wired as the station wires them."""
    from edge.controller.fleet_link import JournalResults, feed_from
    from edge.controller.journal import Journal
    from edge.fleet.edge_node import SparkplugEdgeNode

    nodes, journals = [], []
    for i in range(count):
        journal = Journal(Path(workdir) / f"station-{i:03d}" / "journal.sqlite3")
        await journal.open()
        section = SparkplugSection(
            enabled=True, broker=broker_url, group_id="bench", primary_host_id=HOST_ID, reconnect_max_s=1.0
        )
        node = SparkplugEdgeNode(sparkplug_settings(section, f"station-{i:03d}"), JournalResults(journal))
        feed_from(journal, node)
        nodes.append(node)
        journals.append(journal)
    return nodes, journals


async def _line(node: Any, journal: Any, index: int, count: int, bags: int, rate_hz: float) -> None:
    """One station's bags: busy, a result journalled, ready again, every ``1/rate_hz`` s (staggered)."""
    from edge.fieldbus.base import StationStatus
    from edge.packml import State
    from edge.results import BagResult, ResultStatus

    await asyncio.sleep(index / count / rate_hz)
    for b in range(bags):
        node.set_status(StationStatus(state=State.EXECUTE, busy=True))
        seq = await journal.record_arrival("bench")
        result = BagResult(ResultStatus.OK, length_mm=600.0 + b % 7, width_mm=400.0 + index % 5,
                           height_mm=200.0, volume_l=48.0, cycle_time_ms=12000)  # fmt: skip
        await journal.finalise(seq, result)
        node.set_status(StationStatus(state=State.EXECUTE, ready=True))
        await asyncio.sleep(1.0 / rate_hz)


async def _stations(
    broker_url: str, workdir: str, count: int, bags: int, rate_hz: float, backlog: int
) -> dict[str, Any]:
    """The child process's work: ``backlog`` results journalled per station before its link starts
    (store-and-forward: drained as historical), then the stations online, their bags made and
    forwarded; what was sent."""
    from edge.results import BagResult, ResultStatus

    nodes, journals = await _open_stations(broker_url, workdir, count)
    held = BagResult(ResultStatus.OK, length_mm=500.0, width_mm=300.0, height_mm=150.0, cycle_time_ms=12000)
    for j in journals:
        for _ in range(backlog):
            await j.finalise(await j.record_arrival("bench"), held)
    t_link = time.monotonic()
    tasks = [asyncio.ensure_future(n.run()) for n in nodes]
    deadline = time.monotonic() + 30 + backlog * count / 100
    while not all(n.link_status()["state"] == "online" and n.backlog == 0 for n in nodes):
        if time.monotonic() > deadline:
            raise EdgeError("bench: the stations did not come online and drain in time (is the host up?)")
        await asyncio.sleep(0.01)
    drain_s = time.monotonic() - t_link
    cpu0, t0 = _cpu_s(), time.monotonic()
    await asyncio.gather(
        *(_line(n, j, i, count, bags, rate_hz) for i, (n, j) in enumerate(zip(nodes, journals, strict=True)))
    )
    while any(n.backlog for n in nodes):
        await asyncio.sleep(0.05)
    wall, cpu = time.monotonic() - t0, _cpu_s() - cpu0
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    sent = {
        f"station-{i:03d}": [r.sequence for r in await j.history() if r.final] for i, j in enumerate(journals)
    }
    for j in journals:
        await j.aclose()
    return {"cpu_s": cpu, "wall_s": wall, "sent": sent, "drain_s": drain_s}


def _proc_cpu_s(pid: int | None) -> float | None:
    """CPU seconds (user + system) of another process, from /proc (None where it cannot be read)."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _station_process(
    broker_url: str, workdir: str, stations: int, bags: int, rate_hz: float, backlog: int, out: Any
) -> None:
    from edge.log import configure_logging

    configure_logging("error", "json")
    try:
        out.put(asyncio.run(_stations(broker_url, workdir, stations, bags, rate_hz, backlog)))
    except Exception as exc:
        out.put({"error": f"{type(exc).__name__}: {exc}"})


def _host(broker_url: str, record: FleetRecord, latencies: list[float]) -> FleetWatch:
    """The primary host, noting each live bag's latency as the record takes it."""

    def on_bag(bag: FleetBag, new: bool) -> None:
        if new and not bag.historical:
            latencies.append(bag.received_ms - bag.finished_at_ms)

    return FleetWatch(parse_broker(broker_url), HOST_ID, record, on_bag=on_bag)


def bench_fleet(
    *,
    stations: int,
    bags: int,
    rate_hz: float = 1.0,
    backlog: int = 0,
    broker_url: str | None = None,
    timeout_s: float = 600.0,
) -> dict[str, Any]:
    if stations < 1 or bags < 1 or not rate_hz > 0 or backlog < 0:
        raise EdgeError("--stations and --bags must be >= 1, --rate > 0 and --backlog >= 0")
    work = Path(tempfile.mkdtemp(prefix="edge-bench-fleet-"))
    broker = None
    if broker_url is None:
        broker = Mosquitto(work / "broker")
        broker.start()
        broker_url = broker.url
    pid = broker.pid if broker is not None else None
    try:
        return asyncio.run(_run(work, broker_url, stations, bags, rate_hz, backlog, timeout_s, pid))
    finally:
        if broker is not None:
            broker.stop()


@dataclass
class _Window:
    """What the host saw between the first live bag and the last bag."""

    messages0: int | None = None
    t_first: float = 0.0
    t_last: float = 0.0


async def _wait_stations(proc: Any, queue: Any, watch: FleetWatch, latencies: list[float],
                         window: _Window, deadline: float) -> dict[str, Any]:  # fmt: skip
    """The child's report once it is done; the host's window starts at its first live bag."""
    result = asyncio.get_running_loop().run_in_executor(None, queue.get)
    while not result.done():
        if time.monotonic() > deadline:
            proc.kill()
            raise EdgeError("bench: the stations did not finish in time")
        if latencies and window.messages0 is None:
            window.messages0, window.t_first = watch.counters.messages, time.monotonic()
        await asyncio.sleep(0.05)
    out: dict[str, Any] = result.result()
    proc.join(timeout=10)
    if "error" in out:
        raise EdgeError(f"bench stations failed: {out['error']}")
    # The host may be a little behind the stations' last PUBACK.
    want = sum(len(v) for v in out["sent"].values())
    while watch.counters.bags_new < want and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    window.t_last = time.monotonic()
    return out


async def _run(work: Path, broker_url: str, stations: int, bags: int, rate_hz: float, backlog: int,
               timeout_s: float, broker_pid: int | None = None) -> dict[str, Any]:  # fmt: skip
    record = FleetRecord(work / "fleet.sqlite")
    latencies: list[float] = []
    watch = _host(broker_url, record, latencies)
    host_task = asyncio.ensure_future(watch.run())
    async with asyncio.timeout(15):
        await watch.online.wait()
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    args = (broker_url, str(work / "stations"), stations, bags, rate_hz, backlog, queue)
    proc = ctx.Process(target=_station_process, args=args, daemon=True)
    host_cpu0, broker_cpu0, t_start = _cpu_s(), _proc_cpu_s(broker_pid), time.monotonic()
    proc.start()
    window = _Window()
    out = await _wait_stations(proc, queue, watch, latencies, window, time.monotonic() + timeout_s)
    span = max(1e-9, window.t_last - window.t_first)
    host_cpu = _cpu_s() - host_cpu0
    broker_cpu1 = _proc_cpu_s(broker_pid)
    watch.stop()
    await asyncio.gather(host_task, return_exceptions=True)
    rows = [(b.edge_node_id, b.sequence) for b in record.bags()]
    record.close()
    expected = {(node, seq) for node, seqs in out["sent"].items() for seq in seqs}
    wall = out["wall_s"]
    return {
        "stations": stations,
        "bags_per_station": bags,
        "rate_per_station_hz": rate_hz,
        "bags_expected": len(expected),
        "bags_recorded": len(set(rows)),
        "lost": len(expected - set(rows)),
        "duplicated": len(rows) - len(set(rows)),
        "copies_received_and_dropped": watch.counters.duplicates,
        "latency_ms_median": _pct(latencies, 50),
        "latency_ms_p99": _pct(latencies, 99),
        "latency_ms_max": round(max(latencies), 2) if latencies else None,
        "latency_samples": len(latencies),
        "messages_per_s": round((watch.counters.messages - (window.messages0 or 0)) / span, 1),
        "station_cpu_percent_per_station": round(100.0 * out["cpu_s"] / wall / stations, 3),
        "stations_process_cpu_percent": round(100.0 * out["cpu_s"] / wall, 1),
        "host_cpu_percent": round(100.0 * host_cpu / span, 1),
        "broker_cpu_percent": None
        if broker_cpu0 is None or broker_cpu1 is None
        else round(100.0 * (broker_cpu1 - broker_cpu0) / (window.t_last - t_start), 1),
        "backlog_per_station": backlog,
        "backlog_drain_s": round(out["drain_s"], 2),
        "backlog_drained_per_s": round(backlog * stations / out["drain_s"], 1) if backlog else None,
        "wall_s": round(wall, 1),
    }


__all__ = ["bench_fleet"]
