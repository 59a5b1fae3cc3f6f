"""`edge run --sim --external-plc` commissioned by a PLC that is a pymodbus program outside it
(`edge.controller.external_line`), through the faults of issue 18: an e-stop mid-bag and the
operator's recovery, trigger storms, idle sockets filling the server's slots, and kill -9 of the
station with a bag in its cycle.  What the PLC saw is set beside the station's journal."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.config import StationConfig
from edge.controller.external_line import ExternalLine
from edge.controller.fault_plan import parse_faults
from edge.controller.journal import JournalDb
from edge.controller.sim_station import SimulatedStation
from edge.errors import EdgeError
from edge.fieldbus.registers import BY_NAME, StatusBit

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(300)]

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: A quicker rig than the default one (homing ~15 s at 10 deg/s): the tests run in real time.
QUICK_RIG = """[motion.rail]
speed_deg_s = 90.0
accel_deg_s2 = 360.0
homing_speed_deg_s = 60.0
"""


class Station:
    """`edge run --sim --external-plc` in a process of its own, to be killed and started again."""

    def __init__(self, state: Path, port: int, *extra: str) -> None:
        config = state.parent / "quick-rig.toml"
        config.write_text(QUICK_RIG, encoding="utf-8")
        self.state, self.port, self.extra = state, port, ("-c", str(config), *extra)
        self.proc: subprocess.Popen[str] | None = None
        self.log = state.parent / "station.log"

    def start(self) -> None:
        env = {**{k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}, "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "edge", "run", "--sim", "--external-plc", "--state-dir", str(self.state),
             "--modbus-port", str(self.port), "--opcua-port", "0", *self.extra],
            stdout=subprocess.PIPE, stderr=self.log.open("a"), cwd=self.state.parent, env=env, text=True,
        )  # fmt: skip

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)

    def finish(self, timeout_s: float = 60) -> tuple[int, str]:
        assert self.proc is not None
        out, _ = self.proc.communicate(timeout=timeout_s)
        return self.proc.returncode, out


@contextlib.contextmanager
def _station(state: Path, port: int, *extra: str) -> Iterator[Station]:
    st = Station(state, port, *extra)
    st.start()
    try:
        yield st
    finally:
        if st.proc is not None and st.proc.poll() is None:
            st.proc.kill()
            st.proc.wait(timeout=30)


@contextlib.asynccontextmanager
async def _idle_sockets(port: int, n: int) -> AsyncIterator[None]:
    """``n`` connections that never send a frame, holding the server's free slots."""
    writers = []
    for _ in range(n):
        _, w = await asyncio.open_connection("127.0.0.1", port)
        writers.append(w)
    try:
        yield
    finally:
        for w in writers:
            w.close()


def _journal(state: Path) -> list[tuple[int, str | None, bool, bool]]:
    db = JournalDb(state / "journal.sqlite3")
    try:
        return [(r.sequence, r.status, r.final, r.acked) for r in db.history()]
    finally:
        db.close()


async def test_a_pymodbus_plc_runs_the_station_through_an_estop_trigger_storms_and_idle_sockets(
    tmp_path: Path, seed_shelf: Callable[[Path], None]
) -> None:
    port, state = _free_port(), tmp_path / "state"
    seed_shelf(state)
    with _station(state, port, "--bags", "3", "--faults", "estop@2") as st:
        # Each trigger written 20 times back to back: the station takes one and counts the rest.
        line = ExternalLine("127.0.0.1", port, bags=3, burst=20)
        for _ in range(600):  # the station's Modbus server is up before the PLC's link counts
            with contextlib.suppress(OSError):
                _, w = await asyncio.open_connection("127.0.0.1", port)
                w.close()
                break
            await asyncio.sleep(0.1)
        async with _idle_sockets(port, 3):  # 4 slots, 3 held by sockets that never speak
            await asyncio.wait_for(line.run(), 240)
        words = line.plc.words
        await line.aclose()
        code, out = await asyncio.to_thread(st.finish)
    assert code == 0, (out, st.log.read_text()[-3000:])
    seqs = [int(r["sequence"]) for r in line.results]
    assert seqs == [1, 2, 3]  # each bag once, in order
    statuses = [int(r["result_status"]) for r in line.results]
    assert statuses[1] == 3 and statuses[0] != 3 and statuses[2] != 3  # the e-stop bag failed, the others not
    # The operator on the PLC's side recovered from the e-stop: Clear, then Reset and Start again.
    assert line.counts.commands.get("clear", 0) >= 1 and line.counts.commands["start"] >= 2
    # 60 triggers written for 3 bags: 3 cycles (no phantom), the rest refused and counted.
    assert line.counts.triggers_written >= 60
    assert [s for s, *_ in _journal(state)] == [1, 2, 3]
    assert words is not None
    assert words[BY_NAME["arrivals_refused"].address] == line.counts.triggers_written - 3  # every other write
    assert all(final and acked for _, _, final, acked in _journal(state))
    assert "journal: " in out and "0 pending, 0 unacknowledged" in out  # the run's table


async def test_kill_9_with_a_bag_in_its_cycle_loses_nothing_and_shows_nothing_twice(
    tmp_path: Path, seed_shelf: Callable[[Path], None]
) -> None:
    port, state = _free_port(), tmp_path / "state"
    seed_shelf(state)
    with _station(state, port) as st:
        line = ExternalLine("127.0.0.1", port, bags=3)
        run = asyncio.ensure_future(line.run())

        async def until(check: Callable[[], bool]) -> None:
            while not check():
                assert not run.done(), run
                await asyncio.sleep(0.05)

        try:
            async with asyncio.timeout(240):
                # Bag 1 killed 2 s into its cycle (the rail moving), bag 2 just after its trigger.
                for n, into_s in ((0, 2.0), (1, 0.3)):
                    await until(lambda n=n: len(line.results) == n and line.bit(StatusBit.BUSY))  # type: ignore[misc]
                    await asyncio.sleep(into_s)
                    st.kill()
                    st.start()
                await run
        finally:
            run.cancel()
            await asyncio.gather(run, return_exceptions=True)
            await line.aclose()
    journal = _journal(state)
    seqs = [int(r["sequence"]) for r in line.results]
    assert len(seqs) == len(set(seqs)) == 3  # no result taken twice as a new bag
    assert [s for s, *_ in journal] == seqs  # the PLC got every journalled bag, in order
    # A killed bag is finalised at the next start (failed) and published: nothing left pending.
    assert all(final for _, _, final, _ in journal)
    assert all(acked for _, _, _, acked in journal[:-1])  # the last ack may be lost with the kill below
    assert journal[0][1] == "failed"  # killed mid-cycle, finalised by the restarted station


def test_external_plc_refuses_what_it_cannot_do(tmp_path: Path) -> None:
    cfg = StationConfig()
    with pytest.raises(
        EdgeError, match=r"--time-scale 0 with --external-plc: an external PLC runs in real time"
    ):
        SimulatedStation(cfg, bags=1, time_scale=0, external_plc=True, state_dir=tmp_path)
    with pytest.raises(EdgeError, match=r"--faults plc-disconnect needs the built-in PLC"):
        SimulatedStation(
            cfg, bags=2, faults=parse_faults("plc-disconnect@1", 2), external_plc=True, state_dir=tmp_path
        )
    res = CliRunner().invoke(app, ["run", "--external-plc"])
    assert res.exit_code == 2
    assert "--external-plc is for the simulated station; add --sim" in res.output
    res = CliRunner().invoke(app, ["run", "--sim", "--external-plc", "--time-scale", "0", "--bags", "1",
                                   "--state-dir", str(tmp_path / "s")])  # fmt: skip
    assert res.exit_code == 2
    assert "an external PLC runs in real time" in res.output
    assert "Traceback" not in res.output
