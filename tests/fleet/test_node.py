"""The pure Sparkplug edge node: births, deaths, seq, the primary host's STATE, commands, data."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from edge.fieldbus.base import StationStatus
from edge.fleet import metrics as mx
from edge.fleet.config import SparkplugSection, sparkplug_settings
from edge.fleet.node import ANGLE_PERIOD_MS, Disconnect, EdgeNode, Out, Phase
from edge.fleet.payload import DataType, Metric, Payload, decode, encode
from edge.fleet.topics import HostState
from edge.packml import State
from edge.results import BagResult, DimensionQuality, Evidence, Quality, ReasonCode, ResultStatus


def node(host: str | None = None) -> EdgeNode:
    section = SparkplugSection(enabled=True, group_id="plant", primary_host_id=host)
    return EdgeNode(sparkplug_settings(section, "line-1"), "j0")


def outs(actions: list[Out | Disconnect]) -> list[Out]:
    assert all(isinstance(a, Out) for a in actions)
    return [a for a in actions if isinstance(a, Out)]


def report(seq: int, status: ResultStatus = ResultStatus.OK) -> mx.BagReport:
    q = DimensionQuality(Evidence.SEEN_FACE, 1.25)
    if status is ResultStatus.OK:
        result = BagResult(status, length_mm=600.0, width_mm=400.0, height_mm=200.0, volume_l=40.0,
                           cycle_time_ms=11500, quality=Quality(q, q, q))  # fmt: skip
    else:
        result = BagResult(status, ReasonCode.BAG_PARTIAL, "cut", cycle_time_ms=9000)
    return mx.BagReport("j0", seq, datetime(2026, 12, 21, 12, 0, seq, tzinfo=UTC), result)


def test_the_will_and_the_birth_carry_the_sessions_bd_seq() -> None:
    n = node()
    will = n.will(7, 1000)
    assert will.topic == "spBv1.0/plant/NDEATH/line-1"
    assert decode(will.payload).metrics == [Metric("bdSeq", DataType.UINT64, 7, alias=1)]
    nbirth, dbirth = outs(n.connected(1001))
    assert nbirth.topic == "spBv1.0/plant/NBIRTH/line-1" and dbirth.topic == "spBv1.0/plant/DBIRTH/line-1/Rig"
    birth = decode(nbirth.payload)
    assert birth.seq == 0 and decode(dbirth.payload).seq == 1
    by_name = {m.name: m for m in birth.metrics}
    assert by_name["bdSeq"].value == 7 and by_name["Node Control/Rebirth"].value is False
    assert by_name["Properties/Journal"].value == "j0"
    # Every node metric is declared, with its alias and type; bag metrics are null in a birth.
    assert set(by_name) == {d.name for d in mx.NODE_METRICS}
    for d in mx.NODE_METRICS:
        assert (by_name[d.name].alias, by_name[d.name].datatype) == (d.alias, d.datatype)
    assert all(by_name[d.name].value is None for d in mx.BAG_METRICS)
    assert by_name["Bag/Length"].properties == {"engUnit": (DataType.STRING, "mm")}
    assert by_name["Bag/Volume"].properties == {"engUnit": (DataType.STRING, "L")}
    assert n.phase is Phase.ONLINE


def test_a_bd_seq_outside_0_255_is_a_bug() -> None:
    with pytest.raises(ValueError, match="bdSeq 256"):
        node().will(256, 0)


def test_seq_counts_every_message_after_the_birth_and_wraps_at_255() -> None:
    n = node()
    n.will(0, 0)
    n.connected(0)
    seqs = [decode(n.bag(report(i % 50 + 1), i, historical=False).payload).seq for i in range(300)]
    assert seqs[:3] == [2, 3, 4] and seqs[253] == 255 and seqs[254] == 0


def test_with_a_primary_host_nothing_is_born_until_its_state_is_online() -> None:
    n = node(host="scada")
    n.will(0, 0)
    assert "spBv1.0/STATE/scada" in n.subscriptions()
    assert n.connected(10) == [] and n.phase is Phase.WAITING_HOST
    topic = "spBv1.0/STATE/scada"
    assert n.host_state(topic, HostState(False, 5).encode(), 11) == []
    assert n.host_state("spBv1.0/STATE/other", HostState(True, 9).encode(), 11) == []
    born = outs(n.host_state(topic, HostState(True, 20).encode(), 12))
    assert [o.topic.split("/")[2] for o in born] == ["NBIRTH", "DBIRTH"]
    # An older STATE (a stale retained one) changes nothing; a newer offline ends the session.
    assert n.host_state(topic, HostState(False, 19).encode(), 13) == []
    death, disconnect = n.host_state(topic, HostState(False, 21).encode(), 14)
    assert isinstance(death, Out) and death.topic.endswith("/NDEATH/line-1")
    assert isinstance(disconnect, Disconnect) and "scada is offline" in disconnect.why


@pytest.mark.parametrize("data", [b"", b"ONLINE", b'{"online": "yes", "timestamp": 1}', b"[1]"])
def test_a_malformed_state_is_ignored(data: bytes) -> None:
    n = node(host="scada")
    n.will(0, 0)
    n.connected(0)
    assert n.host_state("spBv1.0/STATE/scada", data, 1) == [] and n.phase is Phase.WAITING_HOST


def _cmd(*metrics: Metric) -> bytes:
    return encode(Payload(1, list(metrics)))


def test_rebirth_is_a_new_birth_on_the_same_bd_seq_and_nothing_else_is_accepted() -> None:
    n = node()
    n.will(3, 0)
    n.connected(0)
    n.bag(report(1), 1, historical=False)
    ncmd = "spBv1.0/plant/NCMD/line-1"
    nbirth, _ = outs(n.command(ncmd, _cmd(Metric("Node Control/Rebirth", DataType.BOOLEAN, True)), 5))
    birth = decode(nbirth.payload)
    assert birth.seq == 0 and {m.name: m.value for m in birth.metrics}["bdSeq"] == 3
    # By alias too; false is not a request.
    assert len(n.command(ncmd, _cmd(Metric(None, DataType.BOOLEAN, True, alias=2)), 6)) == 2
    assert n.command(ncmd, _cmd(Metric("Node Control/Rebirth", DataType.BOOLEAN, False)), 7) == []
    refused = n.refused_commands
    assert n.command(ncmd, _cmd(Metric("PackML/State", DataType.INT32, 6)), 8) == []
    assert n.command("spBv1.0/plant/DCMD/line-1/Rig", _cmd(Metric("Angle", DataType.DOUBLE, 30.0)), 9) == []
    assert n.command(ncmd, b"\xff\x00garbage", 10) == []
    assert n.command("spBv1.0/plant/NCMD", _cmd(), 11) == []
    assert n.refused_commands == refused + 4


def test_status_is_reported_by_exception() -> None:
    n = node()
    n.will(0, 0)
    n.connected(0)
    st = StationStatus(state=State.EXECUTE, ready=True)
    (data,) = outs(n.status(st, 10))
    assert data.topic.endswith("/NDATA/line-1")
    sent = {m.alias: m.value for m in decode(data.payload).metrics}
    assert sent == {mx.STATE.alias: 6, mx.STATE_NAME.alias: "Execute", mx.READY.alias: True}
    assert all(m.name is None for m in decode(data.payload).metrics), "data goes by alias only"
    assert n.status(st, 11) == []


def test_the_rig_angle_is_rate_limited_while_moving_and_its_rest_position_is_due_later() -> None:
    n = node()
    n.will(0, 0)
    n.connected(0)
    t = 10_000
    (first,) = outs(n.status(StationStatus(rig_angle_deg=-5.0, busy=True), t))
    assert first.topic.endswith("/DDATA/line-1/Rig")
    assert n.status(StationStatus(rig_angle_deg=-10.0, busy=True), t + 100) == []
    assert n.angle_due_ms == t + ANGLE_PERIOD_MS
    (later,) = outs(n.status(StationStatus(rig_angle_deg=-10.0, busy=True), t + ANGLE_PERIOD_MS))
    assert {m.alias: m.value for m in decode(later.payload).metrics} == {mx.RIG_ANGLE.alias: -10.0}
    assert n.angle_due_ms is None
    # A change of anything else goes at once, the angle with it.
    (stop,) = outs(n.status(StationStatus(rig_angle_deg=-60.0, busy=False), t + ANGLE_PERIOD_MS + 5))
    assert {m.alias for m in decode(stop.payload).metrics} == {mx.RIG_ANGLE.alias, mx.RIG_BUSY.alias}


def test_a_bag_is_one_ndata_stamped_with_its_finish_time() -> None:
    n = node()
    n.will(0, 0)
    n.connected(0)
    rep = report(4)
    msg = decode(n.bag(rep, 99, historical=True).payload)
    by_alias = {m.alias: m for m in msg.metrics}
    assert {m.alias for m in msg.metrics} == {d.alias for d in mx.BAG_METRICS}
    assert all(m.is_historical and m.timestamp_ms == mx.epoch_ms(rep.finished_at) for m in msg.metrics)
    assert by_alias[mx.BAG_SEQUENCE.alias].value == 4 and by_alias[mx.BAG_LENGTH.alias].value == 600.0
    assert by_alias[mx.BAG_LENGTH_SIGMA.alias].value == 1.25
    failed = {
        m.alias: m.value
        for m in decode(n.bag(report(5, ResultStatus.REJECTED), 99, historical=False).payload).metrics
    }
    assert failed[mx.BAG_STATUS.alias] == "rejected" and failed[mx.BAG_REASON.alias] == "bag_partial"
    assert failed[mx.BAG_LENGTH.alias] is None and failed[mx.BAG_LENGTH_SIGMA.alias] is None


def test_no_bag_leaves_a_node_that_is_not_born() -> None:
    n = node(host="scada")
    n.will(0, 0)
    n.connected(0)
    with pytest.raises(RuntimeError, match="waiting_host"):
        n.bag(report(1), 1, historical=False)


def test_counters_counted_offline_ride_in_the_next_birth() -> None:
    n = node()
    n.set_counters(mx.Counters(ok=10))
    assert n.count(ResultStatus.OK, 1) == [] and n.count(ResultStatus.FAILED, 1) == []
    n.will(0, 0)
    nbirth, _ = outs(n.connected(2))
    values = {m.name: m.value for m in decode(nbirth.payload).metrics}
    assert (values["Bags/Ok"], values["Bags/Failed"], values["Bags/Rejected"]) == (11, 1, 0)
    (data,) = outs(n.count(ResultStatus.REJECTED, 3))
    assert {m.alias: m.value for m in decode(data.payload).metrics} == {mx.BAGS_REJECTED.alias: 1}


def test_a_clean_stop_is_the_rigs_ddeath_then_the_ndeath() -> None:
    n = node()
    assert n.goodbye(0) == [], "nothing to say before a birth"
    n.will(4, 0)
    n.connected(0)
    ddeath, ndeath = n.goodbye(5)
    assert ddeath.topic == "spBv1.0/plant/DDEATH/line-1/Rig" and decode(ddeath.payload).seq == 2
    assert ndeath.topic == "spBv1.0/plant/NDEATH/line-1"
    assert {m.name: m.value for m in decode(ndeath.payload).metrics} == {"bdSeq": 4}
