"""A node-opcua client (another stack than the server's) subscribes, receives an alarm, acknowledges
it and reads history.  Needs Node.js and npm: node-opcua-client is installed from the npm registry
into a temporary folder for the run (or set EDGE_NODE_OPCUA to a folder whose ``node_modules`` holds
it already); skipped where neither is at hand.  The same path with asyncua as the client always runs
(tests/fieldbus/test_opcua_alarms.py, test_opcua_history.py).
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
from pathlib import Path
from typing import Any

import pytest

from edge.controller.journal import JournalDb
from edge.fieldbus.base import StationStatus
from edge.fieldbus.opcua_model import MODEL_URI
from edge.results import BagResult, ReasonCode, ResultStatus
from tests.fieldbus.opcua_helpers import running_server
from tests.npm import npm_install

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(240)]

SCRIPT = Path(__file__).with_name("node_opcua") / "alarm_client.js"
CLIENT = "node-opcua-client@2.182.2"  # pinned: the run does not change with the registry


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture(scope="module")
def node_modules(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``node_modules`` folder holding node-opcua-client: EDGE_NODE_OPCUA's, or one npm installs."""
    if shutil.which("node") is None:
        pytest.skip("node is not installed (the asyncua client tests cover the same path)")
    given = os.environ.get("EDGE_NODE_OPCUA")
    if given:
        modules = Path(given) / "node_modules"
        if not (modules / "node-opcua-client").is_dir():
            pytest.fail(f"EDGE_NODE_OPCUA={given}: no node_modules/node-opcua-client there")
        return modules
    where = npm_install(tmp_path_factory, CLIENT, "node-opcua")
    return where / "node_modules"


async def _line(proc: asyncio.subprocess.Process) -> dict[str, Any]:
    assert proc.stdout is not None
    while True:  # node-opcua's own notices go to stdout too; the script's lines start with @@
        raw = await asyncio.wait_for(proc.stdout.readline(), 30)
        assert raw, "the node client ended early"
        if raw.startswith(b"@@"):
            break
    msg: dict[str, Any] = json.loads(raw[2:])
    assert "error" not in msg, msg["error"]
    return msg


async def test_node_opcua_subscribes_acknowledges_and_reads_history(
    tmp_path: Path, node_modules: Path
) -> None:
    journal = tmp_path / "journal.sqlite3"
    db = JournalDb(journal)
    ok = BagResult(ResultStatus.OK, length_mm=600.0, width_mm=400.0, height_mm=150.0)
    db.finalise(db.record_arrival("test"), ok)
    db.finalise(db.record_arrival("test"), BagResult(ResultStatus.FAILED, ReasonCode.MOTION_FAULT, "stall"))
    db.close()
    # As on the simulated station (`edge run --sim`): node-opcua sends its own certificate, filed on
    # first contact (the trust-folder path is tested with asyncua in test_opcua_server.py).
    async with running_server(tmp_path / "state", journal=journal, sim_auto_trust=True) as server:
        proc = await asyncio.create_subprocess_exec(
            "node", str(SCRIPT), server.endpoint_url, MODEL_URI,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
            env={**os.environ, "NODE_PATH": str(node_modules)},
        )  # fmt: skip
        try:
            assert await _line(proc) == {"ready": True}
            await server.show_status(StationStatus(fault_code=201, fault_text="stall"))
            raised = await _line(proc)
            assert raised["event"]["ConditionName"] == "AxisStall" and raised["event"]["Severity"] == 800
            assert (
                raised["event"]["ActiveState.Id"] is True and raised["event"]["Message"] == "fault 201: stall"
            )
            assert await _line(proc) == {"ack": "Good"}
            acked = await _line(proc)
            assert acked["event"]["AckedState.Id"] is True
            assert await _line(proc) == {"history": "Good", "values": [1, 3]}
            assert await asyncio.wait_for(proc.wait(), 30) == 0
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
