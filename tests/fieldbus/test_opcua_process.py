"""The OPC UA server in a process of its own, as the station runs it by default: SCADA reads what
the station shows, its commands reach the hub, its sessions are counted, and a server that dies
comes back with the station's newest status and result."""

from __future__ import annotations

import asyncio
import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest
from asyncua import ua

from edge.config import config_from_dict, fieldbus_settings
from edge.fieldbus.base import (
    BagArrived,
    CommandReceived,
    FieldbusError,
    FieldbusEvent,
    FieldbusHub,
    Result,
    StationStatus,
)
from edge.fieldbus.factory import build_endpoints
from edge.fieldbus.process import ProcessEndpoint
from edge.packml import Command, State
from edge.results import ReasonCode, ResultStatus
from tests.fieldbus.helpers import result
from tests.fieldbus.opcua_helpers import USERS, client, free_port, station

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]


def _opcua(tmp_path: Path) -> ProcessEndpoint:
    users = [u.model_dump() for u in USERS]
    cfg = config_from_dict(
        {
            "station": {"name": "edge-test", "state_dir": str(tmp_path)},
            "opcua": {
                "port": free_port(),
                "allow_none_policy": True,
                "anonymous": "read",
                "users": users,
                "isolation": "process",
            },
        }
    )
    eps = [e for e in build_endpoints(fieldbus_settings(cfg)) if e.name == "opcua"]
    assert len(eps) == 1 and isinstance(eps[0], ProcessEndpoint), "a process of its own, as configured"
    ep = eps[0]
    ep._backoff_s = (0.1, 0.5)
    return ep


async def _until(check: Any, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.05)


async def _read(url: str, path: list[str]) -> Any:
    async with client(url, "viewer", "view-pw") as c:
        ns, root = await station(c)
        return await (await root.get_child([f"{ns}:{p}" for p in path])).read_value()


async def test_scada_reads_the_station_and_its_commands_reach_the_hub(tmp_path: Path) -> None:
    ep = _opcua(tmp_path)
    hub = FieldbusHub([ep])
    async with hub:
        url = ep.endpoint_url
        assert url is not None and url.startswith("opc.tcp://127.0.0.1:")
        assert ep.pid is not None and ep.pid != os.getpid()
        await hub.set_status(StationStatus(state=State.EXECUTE, rig_homed=True, rig_angle_deg=-60.0))
        await hub.publish_result(result(3, length_mm=612.5))
        assert await _read(url, ["Measurement", "Length"]) == 612.5
        assert await _read(url, ["State", "StateCurrent"]) == 6
        async with client(url, "op", "op-pw") as c:
            await _until(
                lambda: ep.session_count() == 1
            )  # reported by the child, between the station's calls
            ns, root = await station(c)
            assert await root.call_method(f"{ns}:Reset") is True
            assert await root.call_method(f"{ns}:Trigger", ua.Variant("hmi-2", ua.VariantType.String)) is True
        events: list[FieldbusEvent] = []
        async for event in hub.events():
            events.append(event)
            if len(events) == 2:
                break
        assert events == [CommandReceived(Command.RESET, "opcua"), BagArrived("opcua:hmi-2")]
        await _until(lambda: ep.session_count() == 0)
        assert ep.process_status()["restarts"] == 0


async def test_a_server_that_dies_comes_back_showing_the_newest_status_and_result(tmp_path: Path) -> None:
    ep = _opcua(tmp_path)
    await ep.start(lambda e: None)
    try:
        url = ep.endpoint_url
        assert url is not None
        await ep.show_status(StationStatus(state=State.EXECUTE))
        stalled = Result.of(sequence=40, status=ResultStatus.FAILED, reason=ReasonCode.MOTION_FAULT,
                            length_mm=0.0, width_mm=0.0, height_mm=0.0, cycle_time_ms=900)  # fmt: skip
        await ep.show_result(stalled)
        await ep.show_result(result(41, length_mm=700.0))
        assert await _read(url, ["Statistics", "BagsMeasured"]) == 1
        first = ep.pid
        assert first is not None
        os.kill(first, signal.SIGKILL)
        await _until(lambda: ep.pid is None)
        await ep.show_status(StationStatus(state=State.HELD))  # while it is away: kept, not an error
        await _until(lambda: ep.restarts == 1)
        assert ep.pid not in (None, first)
        assert await _read(url, ["State", "StateCurrent"]) == int(State.HELD)
        assert await _read(url, ["Measurement", "Sequence"]) == 41
        assert await _read(url, ["Measurement", "Length"]) == 700.0
        # The counters go on from the station's figures, not from zero (nor from the replay's one).
        await _until(lambda: len(ep._counts) == 2)
        for name, want in (("BagsMeasured", 1), ("BagsFailed", 1), ("BagsRejected", 0)):
            assert await _read(url, ["Statistics", name]) == want, name
        await ep.show_result(result(42))
        assert await _read(url, ["Statistics", "BagsMeasured"]) == 2
    finally:
        await ep.aclose()


async def test_a_server_that_cannot_start_fails_the_start_naming_why(tmp_path: Path) -> None:
    cfg = config_from_dict(
        {
            "station": {"state_dir": str(tmp_path)},
            "opcua": {"auto_trust_clients": True, "port": free_port(), "isolation": "process"},
        }
    )
    ep = next(e for e in build_endpoints(fieldbus_settings(cfg)) if e.name == "opcua")
    with pytest.raises(FieldbusError, match=r"^opcua\.auto_trust_clients is allowed only on the simulated"):
        await ep.start(lambda e: None)
