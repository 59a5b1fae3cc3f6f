"""Small pieces the station's benchmarks share (`edge.controller.bench`, `edge.controller.bench_storms`)."""

from __future__ import annotations

import socket
from collections.abc import Iterable
from typing import Any


def free_port() -> int:
    """A loopback TCP port nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def percentile(values: list[float], q: float) -> float:
    """The ``q``-th percentile (nearest rank) of ``values``, rounded to µs; NaN when there are none."""
    if not values:
        return float("nan")
    s = sorted(values)
    k = min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))
    return round(s[k], 3)


def outcomes(records: Iterable[Any]) -> dict[str, int]:
    """Journal records counted by ``status/reason`` (``ok/-``, ``rejected/low_confidence`` …)."""
    out: dict[str, int] = {}
    for r in records:
        key = f"{r.status}/{r.reason or '-'}"
        out[key] = out.get(key, 0) + 1
    return out
