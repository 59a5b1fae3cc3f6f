"""Injected time: everything that waits asks a `Clock`, so tests run in virtual time.

`MonotonicClock` is the real one.  `VirtualClock` keeps its own time: a sleeper is woken when the
clock has advanced to its deadline, and the clock advances to the earliest deadline once the event
loop has had a few turns to run whatever was runnable.  With ``time_scale=0`` that happens at once (a
ten-second move finishes in microseconds); with ``time_scale=1`` each advance also waits the same span
of real time, so the simulated station runs at the speed of the real one.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import math
import time
from collections.abc import Iterator
from typing import Protocol

from edge.errors import ConfigError


class Clock(Protocol):
    """A source of monotonic time in seconds and a matching sleep."""

    def now(self) -> float:
        """Seconds on a monotonic scale (only differences are meaningful)."""
        ...

    async def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` on this clock's time scale."""
        ...


class MonotonicClock:
    """Real time: ``time.monotonic`` and ``asyncio.sleep``."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds))

    def __repr__(self) -> str:
        return "MonotonicClock()"


class VirtualClock:
    """Virtual time that advances when every task is waiting on it (see the module docstring)."""

    # Loop turns given to runnable tasks before time jumps; they only need enough turns to reach their
    # next sleep, and the pure code driven here gets there in one or two.
    _IDLE_TURNS = 8

    def __init__(self, start_s: float = 0.0, time_scale: float = 0.0) -> None:
        if not math.isfinite(time_scale) or time_scale < 0:
            raise ConfigError(f"clock time_scale = {time_scale!r}: must be a finite number >= 0")
        self._now = float(start_s)
        self.time_scale = float(time_scale)
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()
        self._ticker: asyncio.Task[None] | None = None
        self._holds = 0
        self._released: asyncio.Event | None = None

    def now(self) -> float:
        return self._now

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Keep time still while real work runs (a socket round trip, a measurement in a worker).

        Without it, virtual time would race on while a task waits for something that is not a
        sleep, and e.g. a heartbeat sent over a real socket would look stale in virtual seconds.
        """
        self._holds += 1
        try:
            yield
        finally:
            self._holds -= 1
            if self._holds == 0 and self._released is not None:
                self._released.set()

    def advance(self, seconds: float) -> None:
        """Move time forward by hand (for pure-logic tests that do not sleep)."""
        if seconds < 0 or not math.isfinite(seconds):
            raise ValueError(f"cannot advance a clock by {seconds!r} s")
        self._now += seconds

    async def sleep(self, seconds: float) -> None:
        if not math.isfinite(seconds):
            raise ValueError(f"cannot sleep for {seconds!r} s")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()
        heapq.heappush(self._sleepers, (self._now + max(0.0, seconds), next(self._seq), fut))
        if self._ticker is None or self._ticker.done():
            self._ticker = loop.create_task(self._tick(), name="virtual-clock")
        await fut

    async def _tick(self) -> None:
        while self._sleepers:
            for _ in range(self._IDLE_TURNS):
                await asyncio.sleep(0)
            if not self._sleepers:
                break
            if self._holds:
                self._released = self._released or asyncio.Event()
                self._released.clear()
                await self._released.wait()
                continue
            deadline, _, fut = heapq.heappop(self._sleepers)
            if fut.done():  # its sleeper was cancelled
                continue
            step = max(0.0, deadline - self._now)
            if self.time_scale > 0 and step > 0:
                await asyncio.sleep(step * self.time_scale)
            self._now = max(self._now, deadline)
            fut.set_result(None)

    def __repr__(self) -> str:
        return f"VirtualClock(now={self._now:.6f}, time_scale={self.time_scale})"


def hold_time(clock: Clock) -> contextlib.AbstractContextManager[None]:
    """`VirtualClock.hold` for a virtual clock; nothing for real time, which cannot be held."""
    if isinstance(clock, VirtualClock):
        return clock.hold()
    return contextlib.nullcontext()
