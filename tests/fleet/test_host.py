"""The primary host's state machine, with no broker: scripted node messages in, actions out."""

from __future__ import annotations

import pytest

from edge.fleet import metrics as m
from edge.fleet.bags import FleetBag
from edge.fleet.host import Action, FleetHost, Log, RecordBag, RequestRebirth
from edge.fleet.payload import DataType, Metric, Payload, encode
from edge.fleet.topics import HostState, MessageType, state_topic
from edge.packml import State
from tests.fleet.sparkplug_node import GROUP, JOURNAL, NODE, T0_MS, FakeNode, Message, report

RX = T0_MS + 500  # when the host receives things, unless a test says otherwise


def feed(host: FleetHost, msg: Message, received_ms: int = RX) -> list[Action]:
    return host.handle(msg[0], msg[1], received_ms)


def events(actions: list[Action]) -> list[str]:
    return [a.event for a in actions if isinstance(a, Log)]


def bags(actions: list[Action]) -> list[FleetBag]:
    return [a.bag for a in actions if isinstance(a, RecordBag)]


def rebirths(actions: list[Action]) -> list[RequestRebirth]:
    return [a for a in actions if isinstance(a, RequestRebirth)]


def born(node: FakeNode | None = None) -> tuple[FleetHost, FakeNode]:
    """A host that has seen the node's NBIRTH and its rig's DBIRTH."""
    node = node or FakeNode()
    host = FleetHost()
    assert events(feed(host, node.nbirth())) == ["fleet_node_birth"]
    assert events(feed(host, node.dbirth())) == ["fleet_device_birth"]
    return host, node


def test_birth_makes_the_node_online_with_its_station_values() -> None:
    host, _ = born(FakeNode(bd_seq=3))
    r = host.node(GROUP, NODE)
    assert r is not None
    assert (r.online, r.bd_seq, r.journal, r.state, r.mode, r.ready) == (
        True,
        3,
        JOURNAL,
        "Execute",
        "Production",
        True,
    )
    assert (r.fault_code, r.fault_text, r.bags_ok, r.births, r.gaps) == (0, "", 0, 1, 0)
    assert r.rig_online and r.rig["Homed"] is False
    assert r.last_bag is None and r.bags == 0  # the birth's Bag/... metrics are null: not a bag


def test_a_bag_is_recorded_with_every_value_of_its_ndata() -> None:
    host, node = born(FakeNode(bd_seq=2))
    actions = feed(host, node.bag(report(41)), received_ms=T0_MS + 41_250)
    assert actions == [RecordBag(bags(actions)[0])]
    bag = bags(actions)[0]
    assert bag == FleetBag(
        group_id=GROUP,
        edge_node_id=NODE,
        journal=JOURNAL,
        sequence=41,
        status="ok",
        reason="",
        length_mm=1200.0,
        width_mm=650.0,
        height_mm=300.0,
        volume_l=234.0,
        length_uncertainty_mm=2.5,
        width_uncertainty_mm=2.5,
        height_uncertainty_mm=2.5,
        cycle_time_ms=1800,
        finished_at_ms=T0_MS + 41_000,
        received_ms=T0_MS + 41_250,
        historical=False,
        bd_seq=2,
    )
    assert bag.as_json()["finished_at"] == "2027-01-15T08:00:41.000+00:00"
    r = host.node(GROUP, NODE)
    assert r is not None and r.last_bag == bag and r.bags == 1 and r.bags_per_min == 1.0


def test_a_rejected_bag_has_no_dimensions_and_absent_uncertainties_are_null() -> None:
    host, node = born()
    (bag,) = bags(feed(host, node.bag(report(5, rejected=True, sigma_mm=None))))
    assert (bag.status, bag.reason, bag.length_mm, bag.volume_l) == (
        "rejected",
        "size_out_of_limits",
        None,
        None,
    )
    assert (bag.length_uncertainty_mm, bag.cycle_time_ms) == (None, 900)


def test_status_changes_update_the_station_values_and_log_the_edges() -> None:
    host, node = born()
    actions = feed(host, node.status_change(state=State.HELD, fault_code=12, fault_text="camera timeout"))
    assert events(actions) == ["fleet_node_fault", "fleet_node_state"]
    r = host.node(GROUP, NODE)
    assert r is not None and (r.state, r.fault_code, r.fault_text, r.faults) == (
        "Held",
        12,
        "camera timeout",
        1,
    )
    assert events(feed(host, node.status_change(state=State.EXECUTE, fault_code=0, fault_text=""))) == [
        "fleet_node_fault_cleared",
        "fleet_node_state",
    ]
    assert bags(feed(host, node.ddata([m.RIG_ANGLE.metric(12.5)]))) == []
    r = host.node(GROUP, NODE)
    assert r is not None and r.rig["Angle"] == 12.5 and r.faults == 1 and r.gaps == 0


def test_seq_wraps_after_255_without_a_gap() -> None:
    host, node = born()
    for i in range(300):
        actions = feed(host, node.bag(report(i + 1)))
        assert rebirths(actions) == [], i
    r = host.node(GROUP, NODE)
    assert r is not None and r.gaps == 0 and r.bags == 300


def test_a_seq_gap_is_logged_and_asks_for_a_rebirth_but_keeps_the_bag() -> None:
    host, node = born()
    feed(host, node.bag(report(1)))  # seq 2
    actions = feed(host, node.bag(report(2), seq=7))
    assert events(actions) == ["fleet_seq_gap"]
    assert rebirths(actions) == [RequestRebirth(GROUP, NODE, "seq 7 where 3 was due")]
    assert [b.sequence for b in bags(actions)] == [2]
    assert rebirths(feed(host, node.bag(report(3)))) == []  # counting goes on from the new seq
    out_of_order = feed(host, node.bag(report(4), seq=5))
    assert rebirths(out_of_order) == [RequestRebirth(GROUP, NODE, "seq 5 where 9 was due")]
    r = host.node(GROUP, NODE)
    assert r is not None and r.gaps == 2


def test_data_before_any_birth_asks_for_a_rebirth_and_logs_once() -> None:
    host, node = FleetHost(), FakeNode()
    first = feed(host, node.status_change(state=State.HELD))
    assert events(first) == ["fleet_data_before_birth"]
    assert rebirths(first) == [RequestRebirth(GROUP, NODE, "NDATA before its birth")]
    second = feed(host, node.status_change(state=State.EXECUTE))
    assert events(second) == [] and len(rebirths(second)) == 1  # asked again; the shell limits the rate
    r = host.node(GROUP, NODE)
    assert r is not None and not r.online and r.state is None  # status waits for the birth
    assert events(feed(host, node.nbirth())) == ["fleet_node_birth"]
    r = host.node(GROUP, NODE)
    assert r is not None and r.online and r.state == "Execute"


def test_a_bag_before_any_birth_is_read_with_the_published_aliases() -> None:
    # A restarted host: the broker delivers what its persistent session queued, births long gone.
    host, node = FleetHost(), FakeNode(bd_seq=5)
    actions = feed(host, node.bag(report(12)), received_ms=T0_MS + 20_000)
    assert rebirths(actions) == [RequestRebirth(GROUP, NODE, "NDATA before its birth")]
    (bag,) = bags(actions)
    assert (bag.journal, bag.sequence, bag.length_mm, bag.bd_seq) == (JOURNAL, 12, 1200.0, None)
    r = host.node(GROUP, NODE)
    assert r is not None and r.bags == 1 and r.last_bag == bag and not r.online


def test_device_data_before_its_birth_asks_for_a_rebirth() -> None:
    host, node = FleetHost(), FakeNode()
    feed(host, node.nbirth())
    actions = feed(host, node.ddata([m.RIG_BUSY.metric(True)]))
    assert rebirths(actions) == [RequestRebirth(GROUP, NODE, "DDATA before the birth of device Rig")]


def test_death_ends_the_birth_with_its_bd_seq_and_a_stale_death_is_ignored() -> None:
    host, node = born(FakeNode(bd_seq=4))
    assert events(feed(host, node.ndeath(bd_seq=3))) == ["fleet_stale_death"]  # an older session's will
    r = host.node(GROUP, NODE)
    assert r is not None and r.online
    assert events(feed(host, node.ndeath())) == ["fleet_node_death"]
    r = host.node(GROUP, NODE)
    assert r is not None and not r.online and not r.rig_online
    assert events(feed(host, node.ndeath())) == ["fleet_stale_death"]  # a second copy changes nothing
    after = feed(host, node.bag(report(9)))
    assert rebirths(after) == [RequestRebirth(GROUP, NODE, "NDATA after its death")]
    assert [b.sequence for b in bags(after)] == [9]  # the bag is kept all the same


def test_a_late_will_of_the_old_session_does_not_end_the_new_birth() -> None:
    host, node = born(FakeNode(bd_seq=0))
    node.bd_seq = 1
    feed(host, node.nbirth())  # the node reconnected before the broker published its old will
    assert events(feed(host, node.ndeath(bd_seq=0))) == ["fleet_stale_death"]
    r = host.node(GROUP, NODE)
    assert r is not None and r.online and r.bd_seq == 1 and r.births == 2


def test_a_rebirth_restarts_the_seq() -> None:
    host, node = born()
    for i in range(5):
        feed(host, node.bag(report(i)))
    assert rebirths(feed(host, node.nbirth())) == []
    assert rebirths(feed(host, node.bag(report(6)))) == []


def test_an_unknown_alias_is_counted_and_asks_for_a_rebirth() -> None:
    host, node = born()
    stray = Metric(None, DataType.INT32, 5, alias=999)
    actions = feed(host, node.ndata([stray, m.STATE_NAME.metric("Held")]))
    assert events(actions) == ["fleet_unknown_alias", "fleet_node_state"]
    assert rebirths(actions) == [RequestRebirth(GROUP, NODE, "unknown alias 999")]
    assert host.errors == 1
    r = host.node(GROUP, NODE)
    assert r is not None and r.errors == 1 and r.state == "Held"  # what could be read was


def test_garbage_payload_and_garbage_topic_are_logged_and_counted_never_raised() -> None:
    host, node = born()
    assert events(host.handle(node.topic(MessageType.NDATA), b"\xff\xff\xff not protobuf", RX)) == [
        "fleet_bad_payload"
    ]
    assert events(host.handle(node.topic(MessageType.NDATA), b"", RX)) == [
        "fleet_bad_payload"
    ]  # no timestamp
    for topic in ("spBv1.0/plant/NSPAM/station-1", "spBv1.0/plant", "other/thing", "spBv1.0/plant/DDATA/n"):
        assert events(host.handle(topic, b"x", RX)) == ["fleet_bad_topic"], topic
    assert host.errors == 6 and host.messages == 8
    r = host.node(GROUP, NODE)
    assert r is not None and r.errors == 2 and r.online


def test_a_bag_with_a_wrong_value_type_is_logged_not_recorded() -> None:
    host, node = born()
    bad = [
        x if x.alias != m.BAG_LENGTH.alias else m.BAG_LENGTH.metric(None)
        for x in m.bag_metrics(report(1), historical=False)
    ]
    bad = [*bad[:-1], Metric(None, DataType.STRING, "yesterday", alias=m.BAG_FINISHED.alias)]
    actions = feed(host, node.ndata(bad))
    assert events(actions) == ["fleet_bad_bag"] and bags(actions) == []
    msg = next(a for a in actions if isinstance(a, Log)).fields["error"]
    assert msg == "Bag/Finished At is 'yesterday', not an integer"


def test_historical_and_duplicate_bags_are_recorded_each_time_but_counted_once() -> None:
    host, node = born()
    live = feed(host, node.bag(report(10)), received_ms=T0_MS + 10_100)
    again = feed(host, node.bag(report(10)), received_ms=T0_MS + 10_200)  # a QoS 1 redelivery
    # The node's next birth re-sends its last bags as historical.
    feed(host, node.nbirth())
    replay = [feed(host, node.bag(report(s), historical=True), received_ms=T0_MS + 11_000) for s in (9, 10)]
    assert [b.sequence for b in bags(live) + bags(again)] == [10, 10]
    assert [(b.sequence, b.historical) for a in replay for b in bags(a)] == [(9, True), (10, True)]
    r = host.node(GROUP, NODE, now_ms=T0_MS + 11_000)
    assert r is not None
    assert (r.bags, r.historical, r.duplicates) == (2, 1, 2)
    assert r.bags_per_min == 1.0  # only live bags count towards the rate
    assert r.last_bag is not None and r.last_bag.sequence == 10  # an older historical bag is not "last"
    r = host.node(GROUP, NODE, now_ms=T0_MS + 10_100 + 60_000)
    assert r is not None and r.bags_per_min == 0.0


def test_historical_status_values_do_not_overwrite_the_current_ones() -> None:
    host, node = born()
    old = m.STATE_NAME.metric("Aborted", historical=True)
    feed(host, node.ndata([old]))
    r = host.node(GROUP, NODE)
    assert r is not None and r.state == "Execute"


def test_state_messages_and_commands_are_ignored() -> None:
    host = FleetHost()
    other = HostState(online=True, timestamp_ms=T0_MS).encode()
    assert host.handle(state_topic("scada-1"), other, RX) == []
    assert host.handle(state_topic("edge-fleet"), b"not json", RX) == []
    ncmd = encode(Payload(T0_MS, [Metric(m.REBIRTH.name, DataType.BOOLEAN, True)]))
    assert host.handle(FakeNode().topic(MessageType.NCMD), ncmd, RX) == []
    assert host.ignored == 3 and host.errors == 0 and host.snapshot() == []


def test_snapshot_lists_nodes_by_group_and_node() -> None:
    host = FleetHost()
    for group, name in (("b", "n2"), ("a", "n9"), ("b", "n1")):
        feed(host, FakeNode(group=group, node=name).nbirth())
    assert [(r.group_id, r.edge_node_id) for r in host.snapshot()] == [("a", "n9"), ("b", "n1"), ("b", "n2")]
    assert host.snapshot()[0].as_json()["online"] is True


@pytest.mark.parametrize("bd_seq", [None, "zero"])
def test_a_birth_without_a_usable_bd_seq_is_an_error(bd_seq: object) -> None:
    host, node = FleetHost(), FakeNode()
    metrics = [
        x
        for x in m.birth_metrics(
            bd_seq=0, journal_id=JOURNAL, status=node.status, counters=node.counters, timestamp_ms=T0_MS
        )
        if x.name != "bdSeq"
    ]
    if bd_seq is not None:
        metrics.append(Metric("bdSeq", DataType.STRING, str(bd_seq), alias=1))
    actions = host.handle(node.topic(MessageType.NBIRTH), encode(Payload(T0_MS, metrics, seq=0)), RX)
    assert events(actions) == ["fleet_bad_birth"]
    r = host.node(GROUP, NODE)
    assert r is not None and not r.online
