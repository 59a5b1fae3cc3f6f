"""`edge bench soak --storms`: the station through the storms of issue 18, with a PLC outside it.

The station runs as `edge run --sim --external-plc` in a process of its own, so it can be killed;
the PLC is `ExternalLine` (pymodbus) in this process, and its own result-block reads, one every
50 ms, are the Modbus latency figures.  Each phase starts a fresh station on a fresh state
directory, runs ``bags`` bags through it, then stops it with SIGTERM and reads its journal:

* ``kill``: kill -9 four times: 2 s into a bag's cycle, as a result is shown, 0.3 s after a trigger
  is taken, and just after the PLC took a result (its ack in flight); started again each time;
* ``disk``: after the first result, a ballast file takes the state directory's file system below
  the journal's floor (``[journal] min_free_mb``, set 200 MB under the free space at the start); it
  is removed once the PLC has seen fault 301, and the PLC's operator clears the fault;
* ``triggers``: every trigger written 20 times back to back, and a second client writing 20 more
  while each bag is in its cycle;
* ``logins``: wrong-password OPC UA logins (`edge.fieldbus.login_storm`, 3 clients) all through.

Per phase: lost (journalled but never final, or final and never seen by the PLC), duplicated (a
sequence the PLC took twice as new, or journalled twice), unacknowledged, phantom cycles (journal
records beyond the bags the line delivered), Modbus p50/p99/max over the reads made while the
station was in Execute, and the station's peak resident size (shell, worker and OPC UA process).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from edge.config import load_config, toml_value
from edge.controller.bench_common import free_port, outcomes, percentile
from edge.controller.bench_memory import children_mem, process_mem
from edge.controller.external_line import ExternalLine
from edge.controller.journal import JournalDb
from edge.errors import EdgeError
from edge.fieldbus.registers import BY_NAME, TRIGGER_COMMAND, StatusBit
from edge.log import get_logger
from edge.packml import State

log = get_logger("bench.storms")

PHASES = ("kill", "disk", "triggers", "logins")
FAULT_STATE_DIR_FULL = 301
P99_TARGET_MS = 10.0


def _toml(data: dict[str, Any], prefix: str = "") -> str:
    """A TOML text for config data: scalars first, then each table (nested tables dotted)."""
    lines = [f"{k} = {toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    out = ("\n".join(lines) + "\n") if lines else ""
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{prefix}{k}"
            out += f"\n[{name}]\n" + _toml(v, f"{name}.")
    return out


def write_config(base: Path | None, target: Path, overrides: dict[str, dict[str, Any]]) -> Path:
    """``base`` (a station TOML, or the defaults) with ``overrides`` per section, written to ``target``."""
    data: dict[str, Any] = tomllib.loads(base.read_text(encoding="utf-8")) if base is not None else {}
    for section, values in overrides.items():
        data.setdefault(section, {}).update(values)
    target.write_text(_toml(data), encoding="utf-8")
    return target


class StationProcess:
    """`edge run --sim --external-plc` in a process of its own."""

    def __init__(self, config: Path, state: Path, modbus_port: int, opcua_port: int) -> None:
        self.args = [
            sys.executable, "-m", "edge", "run", "--sim", "--external-plc", "-c", str(config),
            "--state-dir", str(state), "--modbus-port", str(modbus_port), "--opcua-port", str(opcua_port),
        ]  # fmt: skip
        self.log_path = state.parent / f"{state.name}.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.peak_rss_mb = 0.0
        self.kills = 0

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
        with self.log_path.open("ab") as err:
            self.proc = subprocess.Popen(self.args, stdout=subprocess.DEVNULL, stderr=err, env=env)

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)
        self.kills += 1

    def stop(self) -> int:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc is not None else 0
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(timeout=30)

    def sample(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        kids = children_mem(self.proc.pid)
        total = process_mem(self.proc.pid) + kids["worker"] + kids["opcua"]
        if not math.isnan(total.rss_mb):  # /proc said nothing: the process was ending
            self.peak_rss_mb = max(self.peak_rss_mb, total.rss_mb)


class Phase:
    """One phase's station, line and clocks; `_phase` drives it, `figures` reports it."""

    def __init__(self, name: str, work: Path, config: Path, bags: int, journal_file: str) -> None:
        self.name, self.bags = name, bags
        self.journal_file = journal_file
        self.state = work / name
        self.modbus_port, self.opcua_port = free_port(), free_port()
        self.station = StationProcess(config, self.state, self.modbus_port, self.opcua_port)
        self.line = ExternalLine(
            "127.0.0.1", self.modbus_port, bags=bags, burst=20 if name == "triggers" else 1
        )
        self.down: list[list[float]] = []  # [killed at, back in Execute at] wall times
        self.notes: dict[str, Any] = {}
        self.started = 0.0

    def state_now(self) -> int | None:
        return None if self.line.plc.words is None else self.line.word("packml_state")

    async def until(
        self, check: Callable[[], bool], run: asyncio.Future[None], timeout_s: float = 120
    ) -> None:
        async with asyncio.timeout(timeout_s):
            while not check():
                if run.done():
                    run.result()
                    raise EdgeError(f"bench storms ({self.name}): the line ended before its phase's step")
                await asyncio.sleep(0.02)

    async def restart(self, run: asyncio.Future[None]) -> None:
        self.station.kill()
        t = time.time()
        self.line.plc.words = None  # what the killed station showed last is not the new one's state
        self.station.start()
        self.down.append([t, float("inf")])
        await self.until(lambda: self.state_now() == State.EXECUTE, run, 180)
        self.down[-1][1] = time.time()

    def figures(self, code: int) -> dict[str, Any]:
        db = JournalDb(self.state / self.journal_file)
        try:
            records = db.history()
        finally:
            db.close()
        seqs = [r.sequence for r in records]
        got = [int(r["sequence"]) for r in self.line.results]
        lost = len({r.sequence for r in records if not r.final} | (set(seqs) - set(got)))
        duplicated = (len(got) - len(set(got))) + (len(seqs) - len(set(seqs)))
        reads = [
            ms
            for t, ms in self.line.plc.read_ms or []
            if t >= self.started and not any(a <= t <= b for a, b in self.down)
        ]
        # None, not NaN, when there are no reads: the figures are JSON
        p50, p99 = (percentile(reads, 50), percentile(reads, 99)) if reads else (None, None)
        out = {
            "bags": self.bags,
            "delivered": self.line.counts.delivered,
            "journal_records": len(records),
            "results_taken": len(got),
            "lost": lost,
            "duplicated": duplicated,
            "unacknowledged": sum(1 for r in records if not r.acked),
            "phantom_cycles": max(0, len(records) - self.line.counts.delivered),
            "repeats_acked_again": self.line.plc.repeats_seen,
            "outcomes": outcomes(records),
            "modbus_reads": len(reads),
            "modbus_p50_ms": p50,
            "modbus_p99_ms": p99,
            "modbus_max_ms": round(max(reads), 3) if reads else None,
            "station_peak_rss_mb": round(self.station.peak_rss_mb, 1),
            "station_exit": code,
            "kills": self.station.kills,
            "triggers_written": self.line.counts.triggers_written,
            "arrivals_refused": self.line.word("arrivals_refused"),
            "operator_commands": self.line.counts.commands,
            **self.notes,
        }
        out["passed"] = (
            lost == 0
            and duplicated == 0
            and out["unacknowledged"] == 0
            and out["phantom_cycles"] == 0
            and len(got) >= self.bags
            and p99 is not None
            and p99 <= P99_TARGET_MS
        )
        return out


async def _kill_steps(ph: Phase, run: asyncio.Future[None]) -> None:
    busy = lambda: ph.line.bit(StatusBit.BUSY)  # noqa: E731
    # 1: 2 s into bag 1's cycle (the rail moving).
    await ph.until(lambda: len(ph.line.results) == 0 and busy(), run)
    await asyncio.sleep(2.0)
    await ph.restart(run)
    # 2: as bag 2's result is shown (before or while the PLC acks it).
    n = len(ph.line.results)
    await ph.until(lambda: ph.line.bit(StatusBit.RESULT_VALID) and ph.line.word("sequence") > n, run)
    await ph.restart(run)
    # 3: 0.3 s after the next trigger was taken.
    n = len(ph.line.results)
    await ph.until(lambda: len(ph.line.results) == n and busy(), run)
    await asyncio.sleep(0.3)
    await ph.restart(run)
    # 4: just after the PLC took a result (its ack on the wire or just committed).
    n = len(ph.line.results)
    await ph.until(lambda: len(ph.line.results) > n, run)
    await ph.restart(run)


async def _disk_steps(ph: Phase, run: asyncio.Future[None]) -> None:
    await ph.until(lambda: len(ph.line.results) >= 1, run, 240)
    usage = shutil.disk_usage(ph.state)
    floor_free = ph.notes["journal_min_free_mb"] * 1024 * 1024
    ballast = ph.state / "ballast.bin"
    size = int(usage.free - floor_free + 100 * 1024 * 1024)
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        os.posix_fallocate(fd, 0, size)
    finally:
        os.close(fd)
    ph.notes["ballast_mb"] = round(size / 1024 / 1024)
    t = time.time()
    await ph.until(lambda: ph.line.word("fault_code") == FAULT_STATE_DIR_FULL, run, 120)
    ph.notes["fault_301_after_s"] = round(time.time() - t, 1)
    await asyncio.sleep(5.0)  # the PLC's operator tries Clear: refused while the disk is full
    ballast.unlink()
    t = time.time()
    await ph.until(lambda: ph.state_now() == State.EXECUTE, run, 120)
    ph.notes["back_in_execute_after_s"] = round(time.time() - t, 1)


async def _trigger_steps(ph: Phase, run: asyncio.Future[None]) -> None:
    """A second client writing the trigger up to 20 times while each bag is in its cycle, each write
    after its own read showed the station busy (a trigger while it is ready is a real arrival)."""
    from pymodbus.client import AsyncModbusTcpClient
    from pymodbus.exceptions import ModbusException

    written = failed = 0
    ph.notes.update(storm_writes_during_cycles=0, storm_writes_failed=0)
    status = BY_NAME["status_bits"].address
    cycles = 0
    while not run.done():
        # The next cycle: busy again after the last storm's cycle ended.
        while ph.line.bit(StatusBit.BUSY) and not run.done():
            await asyncio.sleep(0.02)
        while not ph.line.bit(StatusBit.BUSY) and not run.done():
            await asyncio.sleep(0.02)
        if run.done():
            break
        cycles += 1
        client = AsyncModbusTcpClient(
            "127.0.0.1", port=ph.modbus_port, timeout=2, retries=0, reconnect_delay=0
        )
        try:
            if not await client.connect():
                failed += 1
                continue
            for _ in range(20):
                try:
                    rr = await client.read_holding_registers(status, count=1)
                    if rr.isError() or not rr.registers[0] >> StatusBit.BUSY & 1:
                        break
                    rr = await client.write_register(BY_NAME["command"].address, TRIGGER_COMMAND)
                except ModbusException:
                    failed += 1
                    break
                if rr.isError():
                    failed += 1
                else:
                    written += 1
        finally:
            client.close()
            ph.notes.update(
                storm_cycles=cycles, storm_writes_during_cycles=written, storm_writes_failed=failed
            )


async def _login_steps(ph: Phase, run: asyncio.Future[None]) -> None:
    """Login storms, one after another, from the station's first Execute until the line is done."""
    await ph.until(lambda: ph.state_now() == State.EXECUTE, run, 180)
    url = f"opc.tcp://127.0.0.1:{ph.opcua_port}/edge/"
    tally = {"login_storms": 0, "logins_refused": 0, "logins_failed_otherwise": 0}
    ph.notes.update(tally)
    while not run.done():
        storm = await asyncio.create_subprocess_exec(
            "nice", "-n", "19", sys.executable, "-m", "edge.fieldbus.login_storm", url, "operator", "3", "10",
            "none", stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            out, _ = await storm.communicate()
        except asyncio.CancelledError:
            with contextlib.suppress(ProcessLookupError):
                storm.kill()
            await storm.wait()
            raise
        tally["login_storms"] += 1
        with contextlib.suppress(ValueError, IndexError):
            counts = json.loads(out.decode().strip().splitlines()[-1])
            tally["logins_refused"] += int(counts.get("refused", 0))
            tally["logins_failed_otherwise"] += int(counts.get("other", 0))
            for kind, n in counts.items():  # what the others were, by exception type
                if kind not in ("refused", "accepted", "other"):
                    tally[f"logins_{kind}"] = tally.get(f"logins_{kind}", 0) + int(n)
            if counts.get("accepted"):
                raise EdgeError(f"bench storms: a wrong password was accepted ({counts})")
        ph.notes.update(tally)


STEPS = {"kill": _kill_steps, "disk": _disk_steps, "triggers": _trigger_steps, "logins": _login_steps}


async def _phase(ph: Phase) -> dict[str, Any]:
    ph.station.start()
    run = asyncio.ensure_future(ph.line.run())
    steps = asyncio.ensure_future(STEPS[ph.name](ph, run))
    sampler = asyncio.ensure_future(_sample(ph))
    try:
        await ph.until(lambda: ph.state_now() == State.EXECUTE, run, 180)
        ph.started = time.time()
        async with asyncio.timeout(60 + 60 * ph.bags + 60 * len(ph.down) + 300):
            if ph.name in ("logins", "triggers"):  # storms until the line is done
                await run
                await asyncio.wait({steps}, timeout=5)
            else:
                await steps
                await run
        await asyncio.gather(steps, return_exceptions=True)
        for _ in range(50):  # the last ack committed before the stop
            if not ph.line.bit(StatusBit.RESULT_VALID):
                break
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.0)
    finally:
        for t in (run, steps, sampler):
            t.cancel()
        await asyncio.gather(run, steps, sampler, return_exceptions=True)
        await ph.line.aclose()
        code = await asyncio.to_thread(ph.station.stop)
    return ph.figures(code)


async def _sample(ph: Phase) -> None:
    while True:
        await asyncio.to_thread(ph.station.sample)  # reading smaps takes ms: not on the PLC's loop
        await asyncio.sleep(1.0)


def bench_storms(config: Path | None, *, bags: int, phases: tuple[str, ...] = PHASES) -> dict[str, Any]:
    """Run each of ``phases`` with ``bags`` bags; the figures per phase and whether all passed."""
    if bags < 4:
        raise EdgeError(
            f"--bags {bags}: the storms need at least 4 bags a phase (the kill phase kills 4 times)"
        )
    unknown = [p for p in phases if p not in PHASES]
    if unknown:
        raise EdgeError(f"unknown storm phase {unknown[0]!r}; the phases are {', '.join(PHASES)}")
    journal_file = load_config(config).journal.file  # a bad base config is named before any station starts
    work = Path(tempfile.mkdtemp(prefix="edge-bench-storms-"))
    out: dict[str, Any] = {"bags_per_phase": bags, "work_dir": str(work), "phases": {}}
    t0 = time.perf_counter()
    for name in phases:
        overrides: dict[str, dict[str, Any]] = {}
        notes: dict[str, Any] = {}
        if name == "disk":
            free_mb = shutil.disk_usage(work).free / 1024 / 1024
            floor = max(64, int(free_mb - 200))
            overrides["journal"] = {"min_free_mb": floor}
            notes["journal_min_free_mb"] = floor
        config_path = write_config(config, work / f"{name}.toml", overrides)
        ph = Phase(name, work, config_path, bags, journal_file)
        ph.notes.update(notes)
        log.info("bench_storm_phase", phase=name, bags=bags)
        t = time.perf_counter()
        out["phases"][name] = asyncio.run(_phase(ph))
        out["phases"][name]["wall_s"] = round(time.perf_counter() - t, 1)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    out["passed"] = all(p["passed"] for p in out["phases"].values())
    return out
