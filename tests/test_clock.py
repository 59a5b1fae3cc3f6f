"""The injected clocks."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from edge.clock import MonotonicClock, VirtualClock
from edge.errors import ConfigError


def test_virtual_sleepers_wake_in_deadline_order_without_real_time() -> None:
    async def scenario() -> list[tuple[str, float]]:
        clock = VirtualClock(start_s=100.0)
        woke: list[tuple[str, float]] = []

        async def sleeper(name: str, s: float) -> None:
            await clock.sleep(s)
            woke.append((name, clock.now()))

        await asyncio.gather(sleeper("long", 3600.0), sleeper("short", 0.25), sleeper("mid", 60.0))
        return woke

    t0 = time.perf_counter()
    assert asyncio.run(scenario()) == [("short", 100.25), ("mid", 160.0), ("long", 3700.0)]
    assert time.perf_counter() - t0 < 1.0


def test_cancelled_sleeper_does_not_block_the_others() -> None:
    async def scenario() -> float:
        clock = VirtualClock()
        t = asyncio.create_task(clock.sleep(10.0))
        await asyncio.sleep(0)
        t.cancel()
        await clock.sleep(1.0)
        return clock.now()

    assert asyncio.run(scenario()) == 1.0


def test_time_scale_one_takes_real_time() -> None:
    async def scenario() -> float:
        clock = VirtualClock(time_scale=1.0)
        t0 = time.perf_counter()
        await clock.sleep(0.05)
        return time.perf_counter() - t0

    assert asyncio.run(scenario()) >= 0.045


def test_bad_clock_inputs() -> None:
    with pytest.raises(ConfigError, match=r"clock time_scale = -1: must be a finite number >= 0"):
        VirtualClock(time_scale=-1)
    clock = VirtualClock()
    with pytest.raises(ValueError, match="cannot advance a clock by -1"):
        clock.advance(-1)
    clock.advance(2.5)
    assert clock.now() == 2.5
    with pytest.raises(ValueError, match="cannot sleep for nan s"):
        asyncio.run(clock.sleep(math.nan))
    assert MonotonicClock().now() > 0
