"""The whole simulated station over real loopback sockets, with faults: the journal, the Modbus
registers (read by a second, real pymodbus client) and the OPC UA nodes (a real asyncua client)
must agree, and every bag must end with exactly one final, acknowledged record."""

from __future__ import annotations

import gc
import socket
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from pymodbus.client import AsyncModbusTcpClient

from edge.config import StationConfig, measure_settings
from edge.controller.fault_plan import parse_faults
from edge.controller.journal import JournalDb, wire_sequence
from edge.controller.sim_station import SimulatedStation
from edge.fieldbus.opcua_model import MODEL_URI
from edge.fieldbus.registers import (
    BY_NAME,
    RESULT_BLOCK_COUNT,
    RESULT_BLOCK_START,
    StatusBit,
    value_from_words,
)
from edge.packml import State

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(240)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _reg(words: list[int], name: str) -> Any:
    r = BY_NAME[name]
    raw = value_from_words(words[r.address : r.address + r.width], r.type, "ABCD")
    return raw / r.scale if r.scale != 1 else raw


async def test_simulated_station_end_to_end_with_faults(tmp_path: Path) -> None:
    # What the faults do to the cycle is the subject here, not the uncertainty gate (tested in
    # tests/vision): a bag whose width is known to ±7 mm is published rather than rejected.
    cfg = StationConfig.model_validate(
        {"sim": {"cut_fraction": 0.0, "operator_delay_s": 1.0}, "vision": {"max_uncertainty_mm": 10.0}}
    )
    sim = SimulatedStation(
        cfg, bags=4, faults=parse_faults("plc-disconnect@1,estop@2,bad-frame@3,camera-timeout@4", 4),
        seed=5, time_scale=0.0, modbus_port=_free_port(), opcua_port=_free_port(), state_dir=tmp_path,
    )  # fmt: skip
    seen: dict[str, Any] = {}

    async def read_buses() -> None:
        seen["frozen"] = gc.get_freeze_count()
        # A second Modbus client, as another PLC or an HMI would read the station.
        client = AsyncModbusTcpClient("127.0.0.1", port=sim.modbus_port, timeout=3, retries=0)
        assert await client.connect()
        try:
            rr = await client.read_holding_registers(RESULT_BLOCK_START, count=RESULT_BLOCK_COUNT)
            assert not rr.isError()
            seen["modbus"] = list(rr.registers)
        finally:
            client.close()
        url = sim.opcua_url
        assert url is not None
        async with Client(url, timeout=5) as c:
            ns = await c.get_namespace_index(MODEL_URI)
            meas = c.get_node(ua.NodeId("Measurement", ns))
            names = ("Sequence", "Length", "Width", "Height", "Status", "ReasonCode")
            seen["opcua"] = {
                name: await (await meas.get_child([f"{ns}:{name}"])).read_value()
                for name in (*names, "LengthUncertainty", "LengthEvidence")
            }
            stats = c.get_node(ua.NodeId("Statistics", ns))
            seen["failed"] = await (await stats.get_child([f"{ns}:BagsFailed"])).read_value()

    summary = await sim.run(on_done=read_buses)
    # While it served, no full collection walked the start-up heap (a 60-210 ms loop stall each):
    # frozen once started, collectable again once closed.
    assert seen["frozen"] > 10_000 and gc.get_freeze_count() == 0, seen["frozen"]

    # The journal: one final, acknowledged record per bag, sequences 1..4, the documented outcomes.
    db = JournalDb(tmp_path / cfg.journal.file)
    records = db.history()
    db.close()
    assert [r.sequence for r in records] == [1, 2, 3, 4]
    assert all(r.final and r.acked and r.published_at for r in records)
    by_seq = {r.sequence: r for r in records}
    assert by_seq[1].status == "ok"  # its result waited out the PLC outage, then was acknowledged
    assert (by_seq[2].status, by_seq[2].reason) == ("failed", "interlock")  # e-stop mid-move
    assert by_seq[3].status == "ok"  # the torn frame was caught and the view grabbed again
    assert (by_seq[4].status, by_seq[4].reason) == ("failed", "camera_timeout")
    assert summary.journal_counts == {"ok": 2, "rejected": 0, "failed": 2, "pending": 0, "unacked": 0}
    assert [sorted(r.faults) for r in summary.rows] == [
        ["plc-disconnect"],
        ["estop"],
        ["bad-frame"],
        ["camera-timeout"],
    ]

    # The ok bags are measured to within a few millimetres of the simulator's truth.
    for row in summary.rows:
        if row.status == "ok":
            assert row.true_mm is not None and row.measured_mm is not None
            for t, m in zip(row.true_mm, row.measured_mm, strict=True):
                assert abs(m - t) < 15.0, (row.bag, row.true_mm, row.measured_mm)

    # Registers and OPC UA show the last result, and agree with the journal.
    last = records[-1]
    words = seen["modbus"]
    assert _reg(words, "sequence") == wire_sequence(last.sequence)
    assert _reg(words, "result_status") == 3 and _reg(words, "reason_code") == 7  # failed, camera_timeout
    assert not words[BY_NAME["status_bits"].address] >> StatusBit.RESULT_VALID & 1  # acknowledged
    assert _reg(words, "packml_state") == int(State.EXECUTE)
    ua_vals = seen["opcua"]
    assert ua_vals["Sequence"] == wire_sequence(last.sequence)
    assert (ua_vals["Status"], ua_vals["ReasonCode"]) == (3, 7)
    assert seen["failed"] == 2

    ok_last = by_seq[3]
    # The last ok result as the PLC received it over Modbus equals the journal's figures.
    plc_got = {int(v["sequence"]): v for v in sim.plc.received}
    got = plc_got[wire_sequence(ok_last.sequence)]
    assert got["length_mm"] == pytest.approx(ok_last.length_mm, abs=1e-3)
    assert got["width_mm"] == pytest.approx(ok_last.width_mm, abs=1e-3)
    assert got["height_mm"] == pytest.approx(ok_last.height_mm, abs=1e-3)
    assert sorted(plc_got) == [1, 2, 3, 4]  # each result reached the PLC exactly once
    assert len(sim.plc.received) == 4

    # Every measured bag's quality went from the pipeline to the journal, the report and the PLC;
    # the bags not measured carry none, and read 0 (not known) on both buses.
    for rec in records:
        if rec.status in ("ok", "failed"):  # a rejection carries one when it measured the bag
            assert (rec.quality is not None) == (rec.status == "ok"), (rec.sequence, rec.quality)
        got = plc_got[wire_sequence(rec.sequence)]
        for d, q in rec.quality or ():
            assert got[f"{d}_sigma_01mm"] == pytest.approx(q.uncertainty_mm, abs=0.05)
            assert got[f"{d}_evidence"] == int(q.evidence)
        if rec.quality is None:
            assert all(
                got[f"{d}_{k}"] == 0
                for d in ("length", "width", "height")
                for k in ("sigma_01mm", "evidence")
            )
    assert [row.quality for row in summary.rows] == [rec.quality for rec in records]
    assert (ua_vals["LengthUncertainty"], ua_vals["LengthEvidence"]) == (0.0, "")  # the last bag failed
    assert (_reg(words, "length_sigma_01mm"), _reg(words, "length_evidence")) == (0, 0)


async def test_the_station_keeps_the_last_captures_and_those_of_bags_not_measured_ok(tmp_path: Path) -> None:
    from edge.vision.capture import read_capture
    from edge.vision.pipeline import measure_capture

    cfg = StationConfig.model_validate(
        {"sim": {"cut_fraction": 0.5}, "cycle": {"keep_captures": 2, "keep_rejected_captures": 2}}
    )
    sim = SimulatedStation(
        cfg, bags=6, faults=parse_faults("", 6), seed=2, time_scale=0.0, modbus_port=_free_port(),
        opcua_port=_free_port(), state_dir=tmp_path,
    )  # fmt: skip
    await sim.run()
    db = JournalDb(tmp_path / cfg.journal.file)
    records = db.history()
    db.close()
    names = [f"bag-{r.sequence:08d}" for r in records]
    not_ok = [f"bag-{r.sequence:08d}" for r in records if r.status != "ok"]
    assert 2 <= len(not_ok) < len(records), [(r.sequence, r.status, r.reason) for r in records]
    assert sorted(p.name for p in (tmp_path / "captures").iterdir()) == names[-2:]
    assert sorted(p.name for p in (tmp_path / "captures-rejected").iterdir()) == not_ok[-2:]
    # A kept capture replays to the result the station journalled for it.
    last_rejected = next(r for r in reversed(records) if r.status != "ok")
    replay = measure_capture(read_capture(tmp_path / "captures-rejected" / not_ok[-1]), measure_settings(cfg))
    assert (replay.status, replay.reason.slug) == (last_rejected.status, last_rejected.reason)


async def test_an_opcua_server_that_dies_mid_run_comes_back_and_the_plc_loses_nothing(tmp_path: Path) -> None:
    """OPC UA runs in a process of its own: killed after the first bag, the station measures on,
    the PLC gets every result once, and the new server shows the newest result."""
    import asyncio
    import os
    import signal

    from edge.fieldbus.process import ProcessEndpoint

    cfg = StationConfig.model_validate({"opcua": {"isolation": "process"}})
    sim = SimulatedStation(
        cfg, bags=4, seed=5, time_scale=0.0, modbus_port=_free_port(), opcua_port=_free_port(),
        state_dir=tmp_path,
    )  # fmt: skip
    killed: list[int] = []
    seen: dict[str, Any] = {}

    def opcua() -> ProcessEndpoint:
        ep = next(e for e in sim.hub.endpoints if e.name == "opcua")
        assert isinstance(ep, ProcessEndpoint)
        return ep

    def kill_after_first(n: int) -> None:
        if n == 1 and (pid := opcua().pid) is not None:
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    async def read_opcua() -> None:
        ep = opcua()
        for _ in range(600):  # the new server: started with backoff, in real time
            if ep.restarts >= 1 and ep.pid is not None:
                break
            await asyncio.sleep(0.05)
        seen["restarts"], seen["pid"] = ep.restarts, ep.pid
        url = sim.opcua_url
        assert url is not None
        async with Client(url, timeout=5) as c:
            ns = await c.get_namespace_index(MODEL_URI)
            meas = c.get_node(ua.NodeId("Measurement", ns))
            seen["sequence"] = await (await meas.get_child([f"{ns}:Sequence"])).read_value()

    summary = await sim.run(on_progress=kill_after_first, on_done=read_opcua)
    assert killed and seen["restarts"] >= 1 and seen["pid"] not in (None, killed[0])
    db = JournalDb(tmp_path / StationConfig().journal.file)
    records = db.history()
    db.close()
    assert [r.sequence for r in records] == [1, 2, 3, 4] and all(r.final and r.acked for r in records)
    assert sorted(int(v["sequence"]) for v in sim.plc.received) == [wire_sequence(s) for s in (1, 2, 3, 4)]
    assert summary.journal_counts["unacked"] == 0
    assert seen["sequence"] == wire_sequence(records[-1].sequence), "the new server shows the newest result"
