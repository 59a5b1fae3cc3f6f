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
import ctypes
import functools
import heapq
import itertools
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from typing import Protocol

from edge.errors import ConfigError
from edge.log import get_logger

log = get_logger("clock")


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


# --- wall-clock synchronisation ----------------------------------------------------------------------
#
# A Pi 4 has no real-time clock: until NTP has set it, its wall clock starts from the last shutdown
# (or 1970), and a result stamped then carries a wrong time.  The kernel knows whether its clock is
# disciplined: adjtimex(2) returns TIME_ERROR, and sets STA_UNSYNC, until timesyncd or chrony has
# synchronised it.  Read with modes = 0 the call changes nothing and needs no privilege.

TIME_ERROR = 5  # adjtimex(2) return value: the clock is not synchronised
STA_UNSYNC = 0x0040  # struct timex status bit: the clock is not synchronised


class ClockSync(Protocol):
    """Whether the wall clock is synchronised (NTP), asked before a result is stamped."""

    def synced(self) -> bool: ...


class FixedClockSync:
    """A clock sync status that says what it is told (tests, the simulator, platforms without
    adjtimex)."""

    def __init__(self, synced: bool = True) -> None:
        self.value = synced

    def synced(self) -> bool:
        return self.value

    def __repr__(self) -> str:
        return f"FixedClockSync({self.value})"


class _Timex(ctypes.Structure):
    # The leading fields of struct timex (<sys/timex.h>) in native layout; the padding covers the
    # rest, so the kernel writes into our buffer whatever its exact size on this architecture.
    _fields_ = (
        ("modes", ctypes.c_uint),
        ("offset", ctypes.c_long),
        ("freq", ctypes.c_long),
        ("maxerror", ctypes.c_long),
        ("esterror", ctypes.c_long),
        ("status", ctypes.c_int),
        ("_rest", ctypes.c_byte * 256),
    )


class KernelClockSync:
    """The kernel's own view, from adjtimex(2) with modes = 0 (a read; one syscall, no subprocess)."""

    def __init__(self) -> None:
        if sys.platform != "linux":
            raise OSError(f"adjtimex(2) is not available on {sys.platform}")
        # The C library this process already has loaded (ctypes.util.find_library would run ldconfig).
        try:
            self._adjtimex = ctypes.CDLL(None, use_errno=True).adjtimex
        except AttributeError:
            raise OSError("adjtimex(2) is not in this process's C library") from None
        self._adjtimex.argtypes = (ctypes.POINTER(_Timex),)
        self._adjtimex.restype = ctypes.c_int

    def synced(self) -> bool:
        tx = _Timex()
        state = self._adjtimex(ctypes.byref(tx))
        if state < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"adjtimex failed: {os.strerror(err)}")
        return state != TIME_ERROR and not tx.status & STA_UNSYNC

    def __repr__(self) -> str:
        return "KernelClockSync()"


class CachedClockSync:
    """Asks ``source`` at most once per ``period_s`` (at the first call, then periodically) and logs
    each change, so a caller on a hot path pays for a syscall only now and then."""

    def __init__(
        self, source: ClockSync, period_s: float = 10.0, now: Callable[[], float] = time.monotonic
    ) -> None:
        if not math.isfinite(period_s) or period_s < 0:
            raise ConfigError(f"clock sync period_s = {period_s!r}: must be a finite number >= 0")
        self.source = source
        self.period_s = period_s
        self._now = now
        self._checked_at: float | None = None
        self._synced = False

    def synced(self) -> bool:
        t = self._now()
        if self._checked_at is None or t - self._checked_at >= self.period_s:
            first = self._checked_at is None
            self._checked_at = t
            try:
                synced = self.source.synced()
            except OSError as exc:
                log.warning("clock_sync_unknown", error=str(exc), assumed="not synchronised")
                synced = False
            if first or synced != self._synced:
                _log_sync(synced, first)
            self._synced = synced
        return self._synced

    def __repr__(self) -> str:
        return f"CachedClockSync({self.source!r}, period_s={self.period_s}, synced={self._synced})"


def _log_sync(synced: bool, first: bool) -> None:
    if synced:
        log.info("clock_synchronised", at_start=first)
    else:
        log.warning(
            "clock_not_synchronised",
            at_start=first,
            effect="results are flagged clock_unsynced until NTP has set the clock",
        )


@functools.cache
def system_clock_sync(period_s: float = 10.0) -> CachedClockSync:
    """The station's clock sync status, one per process (the journal and the Modbus server share it):
    the kernel's (cached), or "synced" where there is no adjtimex (a developer's laptop running the
    simulator), said once in the log."""
    try:
        source: ClockSync = KernelClockSync()
    except OSError as exc:
        log.info("clock_sync_not_checked", why=str(exc), assumed="synchronised")
        source = FixedClockSync(True)
    return CachedClockSync(source, period_s)
