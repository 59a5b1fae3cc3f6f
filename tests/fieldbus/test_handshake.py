from __future__ import annotations

import pytest

from edge.fieldbus.handshake import (
    TRANSITIONS,
    Ack,
    ClearValid,
    Handshake,
    HandshakeError,
    HandshakeState,
    Ignored,
    Publish,
    Show,
)
from tests.fieldbus.helpers import result


def test_publish_shows_and_sets_valid() -> None:
    hs = Handshake()
    r1 = result(1)
    assert hs.handle(Publish(r1)) == Show(r1)
    assert hs.state is HandshakeState.SHOWING
    assert hs.result_valid
    assert hs.shown == r1


def test_matching_ack_clears_valid_when_nothing_waits() -> None:
    hs = Handshake()
    hs.handle(Publish(result(1)))
    assert hs.handle(Ack(1)) == ClearValid()
    assert hs.state is HandshakeState.IDLE
    assert not hs.result_valid


def test_newer_result_waits_behind_unacknowledged_one_in_order() -> None:
    hs = Handshake()
    r1, r2, r3 = result(1), result(2), result(3)
    hs.handle(Publish(r1))
    assert isinstance(hs.handle(Publish(r2)), Ignored)
    assert isinstance(hs.handle(Publish(r3)), Ignored)
    assert hs.shown == r1, "a newer result must never overwrite an unacknowledged one"
    assert hs.queued == (r2, r3)
    assert hs.handle(Ack(1)) == Show(r2)
    assert hs.result_valid
    assert hs.handle(Ack(2)) == Show(r3)
    assert hs.handle(Ack(3)) == ClearValid()
    assert hs.queued == ()


def test_stale_or_wrong_ack_changes_nothing() -> None:
    hs = Handshake()
    hs.handle(Publish(result(5)))
    action = hs.handle(Ack(4))
    assert action == Ignored("ack 4 does not match shown sequence 5")
    assert hs.shown is not None and hs.shown.sequence == 5
    assert hs.result_valid


def test_ack_with_nothing_shown_is_ignored() -> None:
    hs = Handshake()
    assert hs.handle(Ack(3)) == Ignored("ack 3 with no result waiting")
    assert hs.state is HandshakeState.IDLE


def test_queue_full_is_refused_with_clear_message() -> None:
    hs = Handshake(max_queued=2)
    for seq in (1, 2, 3):
        hs.handle(Publish(result(seq)))
    with pytest.raises(HandshakeError, match=r"result 4 refused: 2 results already wait .* sequence 1"):
        hs.handle(Publish(result(4)))
    assert [r.sequence for r in hs.queued] == [2, 3]


def test_duplicate_unacknowledged_sequence_is_refused() -> None:
    hs = Handshake()
    hs.handle(Publish(result(9)))
    with pytest.raises(HandshakeError, match="sequence is still unacknowledged"):
        hs.handle(Publish(result(9)))


def test_every_table_rule_is_reachable_and_states_are_covered() -> None:
    states = {s for (s, _, _) in TRANSITIONS}
    assert states == set(HandshakeState)
    assert {rule for (_, rule) in TRANSITIONS.values()} == {"show", "ignore", "enqueue", "advance"}


def test_bad_queue_size_is_refused() -> None:
    with pytest.raises(ValueError, match="max_queued must be at least 1, got 0"):
        Handshake(max_queued=0)
