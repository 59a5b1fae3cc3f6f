"""The result handshake with the PLC, as a pure state machine (no I/O, no asyncio).

A result is *shown* (its values on the wire, "result valid" set) until the peer acknowledges its
sequence number; results published meanwhile wait in order.  Transitions are the `TRANSITIONS`
table; `Handshake.handle` looks an event up and returns what the shell must show.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import Enum

from edge.errors import EdgeError
from edge.fieldbus.base import Result


class HandshakeError(EdgeError, RuntimeError):
    """The handshake cannot take an event (queue full, duplicate sequence)."""


class HandshakeState(Enum):
    IDLE = "idle"  # nothing unacknowledged; result valid is clear
    SHOWING = "showing"  # one result shown, waiting for its ack


@dataclass(frozen=True)
class Publish:
    result: Result


@dataclass(frozen=True)
class Ack:
    sequence: int


HandshakeEvent = Publish | Ack


@dataclass(frozen=True)
class Show:
    """Put this result on the wire with result valid set."""

    result: Result


@dataclass(frozen=True)
class ClearValid:
    """Clear result valid; the last values stay readable."""


@dataclass(frozen=True)
class Ignored:
    """The event changed nothing (e.g. a stale ack); said so for the log."""

    why: str


Action = Show | ClearValid | Ignored

# (state, event kind, guard) -> (next state or None for "decided by the queue", rule name)
# Guards: "match" = the ack names the shown sequence; "other" = any other ack; "-" = no guard.
TRANSITIONS: dict[tuple[HandshakeState, str, str], tuple[HandshakeState | None, str]] = {
    (HandshakeState.IDLE, "publish", "-"): (HandshakeState.SHOWING, "show"),
    (HandshakeState.IDLE, "ack", "-"): (HandshakeState.IDLE, "ignore"),
    (HandshakeState.SHOWING, "publish", "-"): (HandshakeState.SHOWING, "enqueue"),
    (HandshakeState.SHOWING, "ack", "match"): (None, "advance"),
    (HandshakeState.SHOWING, "ack", "other"): (HandshakeState.SHOWING, "ignore"),
}


class Handshake:
    """Show one result at a time until it is acknowledged; queue the rest in order."""

    def __init__(self, max_queued: int = 16) -> None:
        if max_queued < 1:
            raise ValueError(f"max_queued must be at least 1, got {max_queued}")
        self.max_queued = max_queued
        self.state = HandshakeState.IDLE
        self.shown: Result | None = None
        self._queue: deque[Result] = deque()

    def __repr__(self) -> str:
        seq = self.shown.sequence if self.shown else 0
        return f"<Handshake {self.state.value} shown={seq} queued={len(self._queue)}>"

    @property
    def queued(self) -> tuple[Result, ...]:
        return tuple(self._queue)

    @property
    def result_valid(self) -> bool:
        return self.state is HandshakeState.SHOWING

    def handle(self, event: HandshakeEvent) -> Action:
        if isinstance(event, Publish):
            key = (self.state, "publish", "-")
        elif self.state is HandshakeState.SHOWING:
            assert self.shown is not None
            key = (self.state, "ack", "match" if event.sequence == self.shown.sequence else "other")
        else:
            key = (self.state, "ack", "-")
        next_state, rule = TRANSITIONS[key]
        if rule == "show":
            assert isinstance(event, Publish)
            self.shown = event.result
            self.state = HandshakeState.SHOWING
            return Show(event.result)
        if rule == "enqueue":
            assert isinstance(event, Publish)
            self._check_can_queue(event.result)
            self._queue.append(event.result)
            return Ignored(f"sequence {event.result.sequence} queued behind {self._shown_seq()}")
        if rule == "advance":
            if self._queue:
                self.shown = self._queue.popleft()
                return Show(self.shown)
            self.state = HandshakeState.IDLE
            return ClearValid()
        assert next_state is not None
        assert isinstance(event, Ack)
        if self.state is HandshakeState.IDLE:
            return Ignored(f"ack {event.sequence} with no result waiting")
        return Ignored(f"ack {event.sequence} does not match shown sequence {self._shown_seq()}")

    def _shown_seq(self) -> int:
        return self.shown.sequence if self.shown else 0

    def _check_can_queue(self, result: Result) -> None:
        if len(self._queue) >= self.max_queued:
            raise HandshakeError(
                f"result {result.sequence} refused: {self.max_queued} results already wait for the "
                f"PLC to acknowledge sequence {self._shown_seq()}"
            )
        pending = {self._shown_seq(), *(r.sequence for r in self._queue)}
        if result.sequence in pending:
            raise HandshakeError(f"result {result.sequence} refused: that sequence is still unacknowledged")
