"""Shared builders for fieldbus tests."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from edge.fieldbus.base import Result
from edge.results import ReasonCode, ResultStatus


def result(seq: int, length_mm: float = 612.3, width_mm: float = 401.7, height_mm: float = 152.4) -> Result:
    return Result(
        sequence=seq,
        status=ResultStatus.OK,
        reason=ReasonCode.NONE,
        length_mm=length_mm,
        width_mm=width_mm,
        height_mm=height_mm,
        cycle_time_ms=4210 + seq,
        timestamp=datetime(2026, 12, 13, 8, 0, tzinfo=UTC) + timedelta(seconds=seq),
    )
