"""Interoperability with Eclipse Tahu, the Sparkplug reference implementation: its JavaScript codec
(`sparkplug-payload` from npm) decodes what the station publishes, and the station decodes Tahu's
NCMD Rebirth.  Skipped where Node.js or the npm registry is not at hand."""

from __future__ import annotations

import json
import subprocess
from datetime import UTC, datetime
from pathlib import Path

import pytest

from edge.fleet import metrics as mx
from edge.fleet.config import SparkplugSection, sparkplug_settings
from edge.fleet.node import EdgeNode, Out
from edge.results import BagResult, DimensionQuality, Evidence, Quality, ResultStatus
from tests.npm import npm_install

TAHU = "sparkplug-payload@1.0.3"

DECODE = """
const sp = require('sparkplug-payload').get('spBv1.0');
const fs = require('fs');
const long = (k, v) => (v && typeof v === 'object' && 'low' in v && 'high' in v)
  ? Number(BigInt(v.high >>> 0) * (2n ** 32n) + BigInt(v.low >>> 0)) : v;
const out = process.argv.slice(1).map(f => sp.decodePayload(fs.readFileSync(f)));
process.stdout.write(JSON.stringify(out, long));
"""

ENCODE_REBIRTH = """
const sp = require('sparkplug-payload').get('spBv1.0');
const buf = sp.encodePayload({timestamp: Date.now(), metrics: [
  {name: 'Node Control/Rebirth', type: 'Boolean', value: true}]});
process.stdout.write(Buffer.from(buf).toString('hex'));
"""


@pytest.fixture(scope="module")
def tahu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return npm_install(tmp_path_factory, TAHU, "tahu-js")


def _node(tahu: Path, script: str, *args: str) -> str:
    return subprocess.run(
        ["node", "-e", script, *args], cwd=tahu, check=True, capture_output=True, text=True, timeout=60
    ).stdout


def test_tahu_decodes_the_birth_and_a_historical_bag(tahu: Path, tmp_path: Path) -> None:
    n = EdgeNode(sparkplug_settings(SparkplugSection(enabled=True, group_id="plant"), "line-1"), "j-tahu")
    n.will(9, 1000)
    nbirth, _dbirth = n.connected(1001)
    q = DimensionQuality(Evidence.FREE_SPACE, 2.5)
    result = BagResult(ResultStatus.OK, length_mm=612.5, width_mm=401.25, height_mm=198.0, volume_l=47.5,
                       cycle_time_ms=12345, quality=Quality(q, q, q))  # fmt: skip
    finished = datetime(2026, 12, 21, 12, 0, 0, tzinfo=UTC)
    bag = n.bag(mx.BagReport("j-tahu", 77, finished, result), 2000, historical=True)
    files = []
    for name, out in (("nbirth", nbirth), ("bag", bag)):
        assert isinstance(out, Out)
        f = tmp_path / f"{name}.bin"
        f.write_bytes(out.payload)
        files.append(str(f))
    birth, data = json.loads(_node(tahu, DECODE, *files))
    assert birth["seq"] == 0
    named = {m["name"]: m for m in birth["metrics"]}
    assert named["bdSeq"]["value"] == 9 and named["bdSeq"]["type"] == "UInt64"
    assert named["Properties/Journal"]["value"] == "j-tahu"
    assert named["Bag/Length"]["alias"] == mx.BAG_LENGTH.alias and named["Bag/Length"]["type"] == "Double"
    assert named["Bag/Length"]["properties"]["engUnit"]["value"] == "mm"
    assert named["Bag/Volume"]["properties"]["engUnit"]["value"] == "L"
    assert named["Bag/Length"]["value"] is None, "a birth declares the bag metrics null"
    by_alias = {m["alias"]: m for m in data["metrics"]}
    assert data["seq"] == 2
    assert by_alias[mx.BAG_SEQUENCE.alias]["value"] == 77
    assert by_alias[mx.BAG_LENGTH.alias]["value"] == 612.5 and by_alias[mx.BAG_WIDTH.alias]["value"] == 401.25
    assert by_alias[mx.BAG_CYCLE.alias]["value"] == 12345
    assert by_alias[mx.BAG_FINISHED.alias]["value"] == mx.epoch_ms(finished)
    assert all(m["isHistorical"] and m["timestamp"] == mx.epoch_ms(finished) for m in data["metrics"])


def test_the_station_honours_tahus_rebirth(tahu: Path) -> None:
    n = EdgeNode(sparkplug_settings(SparkplugSection(enabled=True, group_id="plant"), "line-1"), "j")
    n.will(0, 0)
    n.connected(0)
    payload = bytes.fromhex(_node(tahu, ENCODE_REBIRTH))
    actions = n.command("spBv1.0/plant/NCMD/line-1", payload, 5)
    assert [a.topic.split("/")[2] for a in actions if isinstance(a, Out)] == ["NBIRTH", "DBIRTH"]
