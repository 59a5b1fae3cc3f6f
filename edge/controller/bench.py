"""Station benchmarks (commands, not timed tests): `edge bench modbus` and `edge bench soak`.

* modbus: a second *process* polls the Modbus server (FC3, the whole result block) every
  ``interval_ms`` while the simulated station measures bags; p50/p99/max latency overall and
  restricted to the moments a measurement was running, plus software time per bag.
* soak: many bags with random faults at time scale 0; counts lost, duplicated and unacknowledged
  results and the resident memory growth of the station process (and of its measurement worker).
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import statistics
import tempfile
import time
from multiprocessing.synchronize import Event as MpEvent
from pathlib import Path
from typing import Any

from edge.config import StationConfig
from edge.controller.bench_common import free_port, outcomes, percentile, results_digest
from edge.controller.bench_memory import MemorySampler
from edge.controller.fault_plan import random_faults
from edge.controller.journal import JournalDb, wire_sequence
from edge.controller.sim_station import SimulatedStation
from edge.errors import EdgeError


def plc_reader(port: int, interval_s: float, stop: MpEvent, out: Any) -> None:
    """The second process: poll like a PLC and record (wall time, latency) of each read."""
    from pymodbus.client import ModbusTcpClient

    from edge.fieldbus.registers import RESULT_BLOCK_COUNT, RESULT_BLOCK_START

    client = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
    samples: list[tuple[float, float]] = []
    errors = 0
    while not stop.is_set() and not client.connect():
        time.sleep(0.2)
    next_t = time.perf_counter()
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            rr = client.read_holding_registers(RESULT_BLOCK_START, count=RESULT_BLOCK_COUNT)
            ok = not rr.isError()
        except Exception:  # a dropped connection is counted, and the reader reconnects
            ok = False
            client.close()
            client.connect()
        dt = time.perf_counter() - t0
        if ok:
            samples.append((time.time(), dt * 1000.0))
        else:
            errors += 1
        next_t += interval_s
        time.sleep(max(0.0, next_t - time.perf_counter()))
    client.close()
    out.put((samples, errors))


#: Fewer reads than this and a p99 is not one: of n reads, round(0.01 (n − 1)) lie above the nearest-rank
#: 99th percentile, so up to 51 reads it is their maximum and up to 150 their second largest.
MIN_READS_FOR_P99 = 200


def read_latency(samples: list[tuple[float, float]], windows: list[tuple[float, float]]) -> dict[str, Any]:
    """The reads' latency figures, overall and restricted to the ``windows`` (wall-time spans) the
    worker was measuring in.  ``samples`` are (wall time, latency ms) per read.  A p99 of fewer than
    `MIN_READS_FOR_P99` reads is reported as null, with a note saying how many there were: it would be
    one of the few largest reads, not a 99th percentile (``max_ms`` still says how large they were)."""
    lat = [ms for _, ms in samples]
    during = [ms for t, ms in samples if any(a <= t <= b for a, b in windows)]
    out: dict[str, Any] = {}
    notes = []
    for suffix, values in (("", lat), ("_while_measuring", during)):
        enough = len(values) >= MIN_READS_FOR_P99
        out[f"reads{suffix}"] = len(values)
        out[f"p50_ms{suffix}"] = percentile(values, 50)
        out[f"p99_ms{suffix}"] = percentile(values, 99) if enough else None
        out[f"max_ms{suffix}"] = round(max(values), 3) if values else None
        if not enough:
            notes.append(
                f"{len(values)} reads{suffix.replace('_', ' ')}: too few for a p99 "
                f"(need {MIN_READS_FOR_P99}); run more --bags or a shorter --interval-ms"
            )
    if notes:
        out["p99_note"] = "; ".join(notes)
    return out


def bench_modbus(
    cfg: StationConfig,
    *,
    bags: int,
    interval_ms: float,
    worker: str,
    time_scale: float,
    sparkplug: bool = False,
) -> dict[str, Any]:
    """Modbus latency while bags are measured; ``sparkplug``: with the Sparkplug edge node on, to a
    Mosquitto started for the run (no primary host, so every result goes out live)."""
    if bags < 1 or not interval_ms > 0:
        raise EdgeError("--bags must be >= 1 and --interval-ms > 0")
    state = Path(tempfile.mkdtemp(prefix="edge-bench-modbus-"))
    with contextlib.ExitStack() as stack:
        if sparkplug:
            from edge.fleet.mosquitto import Mosquitto

            broker = stack.enter_context(Mosquitto(state / "broker"))
            section = cfg.sparkplug.model_copy(update={"enabled": True, "broker": broker.url})
            cfg = cfg.model_copy(update={"sparkplug": section})
        out = _bench_modbus(
            cfg, state, bags=bags, interval_ms=interval_ms, worker=worker, time_scale=time_scale
        )
        if sparkplug:
            fleet = out.pop("_fleet")
            out.update(
                sparkplug=True, sparkplug_forwarded=fleet["forwarded"], sparkplug_backlog=fleet["backlog"]
            )
        else:
            out.pop("_fleet")
        return out


def _bench_modbus(
    cfg: StationConfig, state: Path, *, bags: int, interval_ms: float, worker: str, time_scale: float
) -> dict[str, Any]:
    port = free_port()
    sim = SimulatedStation(cfg, bags=bags, seed=1, time_scale=time_scale, modbus_port=port,
                           opcua_port=free_port(), state_dir=state, measure_worker=worker)  # fmt: skip
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    queue = ctx.Queue()
    proc = ctx.Process(target=plc_reader, args=(port, interval_ms / 1000.0, stop, queue), daemon=True)
    proc.start()

    async def done() -> None:
        stop.set()

    try:
        summary = asyncio.run(sim.run(on_done=done))
        samples, errors = queue.get(timeout=30)
    finally:
        stop.set()
        proc.join(timeout=10)
    # The worker is busy while it prepares each view (during motion) and while it fuses them.
    windows = [r.measure_wall for r in sim.station.cycle.reports if r.measure_wall is not None]
    windows += list(sim.station.measurer.busy_windows)
    # Start-up (the OPC UA server generating its key, the worker importing open3d) is not the
    # steady state a PLC lives with: count from the first bag's arrival on.
    first = min((r.real_wall_start for r in sim.station.cycle.reports), default=0.0)
    samples = [(t, ms) for t, ms in samples if t >= first]
    latency = read_latency(samples, windows)
    fleet = sim.station.fleet.link_status() if sim.station.fleet is not None else None
    soft = [r.software_ms for r in summary.rows]
    meas = [r.measure_ms for r in summary.rows if r.measure_ms > 0]
    fin = [r.finish_ms for r in summary.rows if r.measure_ms > 0]
    return {
        "bags": bags,
        "worker": worker,
        "read_errors": errors,
        **latency,
        "software_ms_per_bag_median": round(statistics.median(soft), 1) if soft else None,
        "software_ms_per_bag_max": round(max(soft), 1) if soft else None,
        "measure_ms_median": round(statistics.median(meas), 1) if meas else None,
        "measure_ms_after_last_view_median": round(statistics.median(fin), 1) if fin else None,
        "software_ms_excluding_measure_median": round(
            statistics.median([r.software_ms - r.finish_ms for r in summary.rows]), 1
        ),
        "loop_lag_worst_ms": round(sim.station.loop_lag.worst_ms, 1),  # start-up included
        "loop_stalls": sim.station.loop_lag.stalls,
        "_fleet": fleet,
    }


def bench_soak(cfg: StationConfig, *, bags: int, fault_rate: float, seed: int) -> dict[str, Any]:
    if bags < 1:
        raise EdgeError(f"--bags {bags}: must be at least 1")
    plan = random_faults(bags, fault_rate, seed)
    state = Path(tempfile.mkdtemp(prefix="edge-bench-soak-"))
    sim = SimulatedStation(cfg, bags=bags, faults=plan, seed=seed, time_scale=0.0, modbus_port=free_port(),
                           opcua_port=free_port(), state_dir=state)  # fmt: skip
    mem = MemorySampler(bags)
    t0 = time.perf_counter()
    summary = asyncio.run(sim.run(on_progress=mem.sample))
    wall = time.perf_counter() - t0
    db = JournalDb(state / cfg.journal.file)
    records = db.history()
    db.close()
    seqs = [r.sequence for r in records]
    received = [int(v["sequence"]) for v in sim.plc.received]
    expected_wire = [wire_sequence(s) for s in seqs]
    lost = bags - sum(1 for r in records if r.final)
    duplicated = (len(seqs) - len(set(seqs))) + (len(received) - len(set(received)))
    unacked = sum(1 for r in records if not r.acked)
    growth = mem.growth_mb
    return {
        "bags": bags,
        "faults_planned": len(plan.by_bag),
        "faults": plan.describe(),
        "records": len(records),
        "lost": lost,
        "duplicated": duplicated,
        "unacknowledged": unacked,
        "plc_received_in_order": received == expected_wire,
        "outcomes": outcomes(records),
        "results_digest": results_digest(records),  # the same for two runs of one seed
        **mem.figures(),
        "wall_s": round(wall, 1),
        "state_dir": str(state),
        "passed": lost == 0 and duplicated == 0 and unacked == 0 and len(records) == bags and growth <= 20.0,
        "summary_rows": len(summary.rows),
    }
