"""A warehouse of three simulated stations, one Mosquitto and the fleet host, all real processes,
through the faults a plant sees: the broker killed and restarted twice, the host away for a while,
a station SIGKILLed and restarted.  Every bag of every station is in the fleet record exactly once,
in order per station, with the L/W/H of that station's journal and of its PLC's registers."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from edge.controller.journal import JournalDb
from edge.fleet.mosquitto import Mosquitto, free_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]

EDGE = [sys.executable, "-m", "edge"]
GROUP = "e2e"
HOST_ID = "scada"


@dataclass
class Proc:
    """One `edge` process, restartable, its output kept in files (one pair per start)."""

    name: str
    args: list[str]
    workdir: Path
    env: dict[str, str]
    runs: list[tuple[Path, Path]] = field(default_factory=list)
    proc: subprocess.Popen[bytes] | None = None
    _files: list[IO[bytes]] = field(default_factory=list)

    def start(self) -> None:
        n = len(self.runs)
        out, err = self.workdir / f"{self.name}.{n}.out", self.workdir / f"{self.name}.{n}.err"
        fo, fe = out.open("wb"), err.open("wb")
        self._files += [fo, fe]
        self.proc = subprocess.Popen(self.args, stdout=fo, stderr=fe, env=self.env, cwd=self.workdir)
        self.runs.append((out, err))

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    def wait(self, timeout: float) -> int:
        assert self.proc is not None
        return self.proc.wait(timeout)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def close(self) -> None:
        if self.alive():
            assert self.proc is not None
            self.proc.kill()
            self.proc.wait(10)
        for f in self._files:
            f.close()

    def stderr(self) -> str:
        return "\n".join(err.read_text(errors="replace") for _, err in self.runs)


def _station_config(path: Path, name: str, broker: Mosquitto) -> None:
    path.write_text(
        f"""
[station]
name = "{name}"

[sparkplug]
enabled = true
broker = "{broker.url}"
group_id = "{GROUP}"
primary_host_id = "{HOST_ID}"
keepalive_s = 5
reconnect_initial_s = 0.2
reconnect_max_s = 1.0
"""
    )


def _fleet_counts(db: Path) -> dict[str, int]:
    if not db.exists():
        return {}
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
        try:
            return dict(con.execute("SELECT edge_node_id, count(*) FROM bags GROUP BY 1").fetchall())
        finally:
            con.close()
    except sqlite3.Error:
        return {}


def _until(cond: Callable[[], bool], timeout_s: float, what: str, procs: list[Proc]) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        for p in procs:
            if p.proc is not None and p.proc.poll() not in (None, 0, -9, -15):
                raise AssertionError(f"{p.name} exited {p.proc.returncode}:\n{p.stderr()[-3000:]}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def _plc_reads(stderr: str) -> list[dict[str, Any]]:
    reads = []
    for line in stderr.splitlines():
        if '"sim_plc_result"' in line:
            try:
                reads.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return reads


def test_three_stations_lose_nothing_through_broker_host_and_station_faults(
    tmp_path: Path, seed_shelf: Callable[[Path], None]
) -> None:
    from tests.fleet.conftest import require_mosquitto

    require_mosquitto()
    broker = Mosquitto(tmp_path / "broker")
    broker.start()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    db = tmp_path / "fleet.sqlite"
    host = Proc(
        "host",
        [
            *EDGE,
            "fleet",
            "watch",
            "--broker",
            broker.url,
            "--host-id",
            HOST_ID,
            "--db",
            str(db),
            "--json-lines",
        ],
        tmp_path,
        env,
    )
    stations: list[Proc] = []
    for i in range(1, 4):
        name = f"line-{i}"
        cfg = tmp_path / f"{name}.toml"
        _station_config(cfg, name, broker)
        seed_shelf(tmp_path / name)
        args = [
            *EDGE, "run", "--sim", "--time-scale", "0", "--seed", str(i), "--config", str(cfg),
            "--state-dir", str(tmp_path / name),
            "--modbus-port", str(free_port()), "--opcua-port", str(free_port()),
        ]  # fmt: skip
        stations.append(Proc(name, args, tmp_path, env))
    everyone = [host, *stations]
    names = [s.name for s in stations]

    def progressed(by: int) -> Callable[[], bool]:
        base = _fleet_counts(db)
        return lambda: all(_fleet_counts(db).get(n, 0) >= base.get(n, 0) + by for n in names)

    try:
        host.start()
        for s in stations:
            s.start()
        _until(progressed(2), 180, "two bags from every station", everyone)
        # 1. The broker is SIGKILLed (it loses what it held in memory) and comes back.
        broker.kill()
        time.sleep(2.0)
        broker.restart()
        _until(progressed(2), 120, "two more bags each after the broker's SIGKILL", everyone)
        # 2. The host goes away (its will says offline): the stations hold their results.
        host.signal(signal.SIGKILL)
        host.wait(10)
        held_from = _fleet_counts(db)
        time.sleep(6.0)
        assert _fleet_counts(db) == held_from
        host.start()
        _until(progressed(2), 120, "two more bags each after the host came back", everyone)
        # 3. A station is SIGKILLed mid-run and restarted on the same journal.
        stations[1].signal(signal.SIGKILL)
        stations[1].wait(10)
        time.sleep(1.0)
        stations[1].start()
        _until(progressed(2), 180, "two more bags each after line-2's restart", everyone)
        # 4. The broker is stopped (SIGTERM: it saves its state) and restarted.
        broker.stop()
        time.sleep(2.0)
        broker.restart()
        _until(progressed(2), 120, "two more bags each after the broker's restart", everyone)
        for s in stations:
            s.signal(signal.SIGTERM)
        for s in stations:
            # 1: a bag the stop cut short stays pending, for the next start to finalise (docs/station.md).
            assert s.wait(90) in (0, 1), s.stderr()[-3000:]
        # Every final result of every journal reaches the host.
        finals: dict[str, dict[int, Any]] = {}
        for s in stations:
            jdb = JournalDb(tmp_path / s.name / "journal.sqlite3")
            try:
                finals[s.name] = {r.sequence: r for r in jdb.history() if r.final}
                assert jdb.unforwarded_count() == 0, f"{s.name}: results the broker never had"
            finally:
                jdb.close()
        _until(
            lambda: all(_fleet_counts(db).get(n, 0) >= len(finals[n]) for n in names),
            60,
            "the last bags",
            [host],
        )
        host.signal(signal.SIGTERM)
        assert host.wait(30) == 0, host.stderr()[-3000:]
    finally:
        for p in everyone:
            p.close()
        broker.stop()

    con = sqlite3.connect(db)
    rows = con.execute(
        "SELECT edge_node_id, journal, sequence, status, length_mm, width_mm, height_mm FROM bags"
    ).fetchall()
    con.close()
    # The host's own record order (its --json-lines, one line per new bag, over both of its runs).
    order: dict[str, list[int]] = {n: [] for n in names}
    for out, _ in host.runs:
        for line in out.read_text().splitlines():
            bag = json.loads(line)
            order[bag["edge_node_id"]].append(bag["sequence"])
    for name in names:
        mine = [r for r in rows if r[0] == name]
        journal = finals[name]
        assert len({r[1] for r in mine}) == 1, "one journal per station"
        assert sorted(r[2] for r in mine) == sorted(journal), f"{name}: every bag exactly once"
        assert len(mine) == len(journal)
        assert order[name] == sorted(order[name]) == sorted(journal), f"{name}: recorded in order"
        for _, _, seq, status, length, width, height in mine:
            rec = journal[seq]
            assert status == rec.status.slug
            assert (length, width, height) == (rec.length_mm, rec.width_mm, rec.height_mm), f"{name} #{seq}"
        # What its PLC read from the registers (float32) is the same bag.
        station = next(s for s in stations if s.name == name)
        reads = _plc_reads(station.stderr())
        assert len({r["sequence"] for r in reads}) >= len(journal) - 2, f"{name}: the PLC read its results"
        for r in reads:
            rec = journal[r["sequence"]]
            if rec.status.slug == "ok":
                got = np.float32([r["length_mm"], r["width_mm"], r["height_mm"]])
                assert (got == np.float32([rec.length_mm, rec.width_mm, rec.height_mm])).all(), f"{name} #{r}"
    # The faults did bite: results were held and then sent from the journals as historical.
    con = sqlite3.connect(db)
    historical = con.execute("SELECT count(*) FROM bags WHERE historical = 1").fetchone()[0]
    con.close()
    assert historical > 0, "the host's absence made the stations hold results"
    assert len(stations[1].runs) == 2
