"""In-memory fieldbus for tests and the simulated station, shipped as gpiozero ships MockFactory.

`MemoryFieldbus` is a complete `Fieldbus`: it records what the controller published and lets a test
(or the simulated PLC) inject events.  `MemoryEndpoint` is the same thing seen from the hub's side.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

from edge.fieldbus.base import EventSink, FieldbusEvent, Result, ResultAcknowledged, StationStatus
from edge.fieldbus.handshake import Ack, Handshake, Publish


class MemoryFieldbus:
    """A `Fieldbus` with no network: published results pass through the same handshake as Modbus."""

    def __init__(self, max_queued: int = 16) -> None:
        self.results: list[Result] = []
        self.statuses: list[StationStatus] = []
        self.handshake = Handshake(max_queued)
        self._events: asyncio.Queue[FieldbusEvent] = asyncio.Queue()

    def __repr__(self) -> str:
        return f"<MemoryFieldbus results={len(self.results)} {self.handshake!r}>"

    async def publish_result(self, result: Result) -> None:
        self.handshake.handle(Publish(result))
        self.results.append(result)

    async def set_status(self, status: StationStatus) -> None:
        self.statuses.append(status)

    def inject(self, event: FieldbusEvent) -> None:
        """Deliver an event as if a peer had sent it; an ack also advances the handshake."""
        if isinstance(event, ResultAcknowledged):
            self.handshake.handle(Ack(event.sequence))
        self._events.put_nowait(event)

    @property
    def status(self) -> StationStatus | None:
        return self.statuses[-1] if self.statuses else None

    async def events(self) -> AsyncIterator[FieldbusEvent]:
        while True:
            yield await self._events.get()


class MemoryEndpoint:
    """A `FieldbusEndpoint` that records what the hub showed it and can emit events into the hub."""

    def __init__(self, name: str = "memory") -> None:
        self.name = name
        self.results: list[Result] = []
        self.statuses: list[StationStatus] = []
        self.started = False
        self.closed = False
        self._sink: EventSink | None = None

    async def start(self, sink: EventSink) -> None:
        self._sink = sink
        self.started = True

    async def show_result(self, result: Result) -> None:
        self.results.append(result)

    async def show_status(self, status: StationStatus) -> None:
        self.statuses.append(status)

    def emit(self, event: FieldbusEvent) -> None:
        if self._sink is None:
            raise RuntimeError(f"endpoint {self.name} is not started")
        self._sink(event)

    async def aclose(self) -> None:
        self.closed = True
