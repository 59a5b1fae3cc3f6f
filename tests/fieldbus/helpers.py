"""Shared builders for fieldbus tests."""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime, timedelta

from edge.fieldbus.base import Result
from edge.results import DimensionQuality, Evidence, Quality, ReasonCode, ResultStatus

#: A typical measured bag: two dimensions seen, the height's far end bounded by free space.
QUALITY = Quality(
    DimensionQuality(Evidence.SEEN_FACE, 1.2),
    DimensionQuality(Evidence.SEEN_FACE, 0.8),
    DimensionQuality(Evidence.FREE_SPACE, 3.46),
)


def result(
    seq: int,
    length_mm: float = 612.3,
    width_mm: float = 401.7,
    height_mm: float = 152.4,
    quality: Quality | None = None,
) -> Result:
    return Result.of(
        sequence=seq,
        status=ResultStatus.OK,
        reason=ReasonCode.NONE,
        length_mm=length_mm,
        width_mm=width_mm,
        height_mm=height_mm,
        cycle_time_ms=4210 + seq,
        timestamp=datetime(2026, 12, 13, 8, 0, tzinfo=UTC) + timedelta(seconds=seq),
        quality=quality,
    )


class Ticks:
    """An injected sleep that returns once per `tick()`: the station's heartbeat (and the clock check
    it runs) stepped by hand, one tick a heartbeat."""

    def __init__(self) -> None:
        self._go = asyncio.Event()

    async def __call__(self, seconds: float) -> None:
        await self._go.wait()
        self._go.clear()

    async def tick(self) -> None:
        self._go.set()
        for _ in range(5):
            await asyncio.sleep(0)
