"""Small pieces the station's benchmarks share (`edge.controller.bench`, `edge.controller.bench_storms`)."""

from __future__ import annotations

import hashlib
import json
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


def results_digest(records: Iterable[Any]) -> str:
    """A short fingerprint of what a run measured: per journal record its sequence, status, reason,
    sizes, volume, cycle time (in the run's clock: virtual at time scale 0) and each size's evidence
    and 1 sigma (to a micrometre: numpy's sums can differ in their last bits with the arrays'
    alignment); no wall-clock stamps.  Two soaks of one seed at time scale 0 give the same digest
    (tests/controller/test_sim_repeatable.py); a pending record counts as pending."""
    rows: list[list[Any]] = []
    for r in records:
        res = r.result
        if res is None:
            rows.append([r.sequence, None])
            continue
        quality = (
            [[d.evidence.value, round(d.uncertainty_mm, 3)] for _, d in res.quality] if res.quality else None
        )
        rows.append([r.sequence, res.status.value, res.reason.slug, res.length_mm, res.width_mm,
                     res.height_mm, res.volume_l, res.cycle_time_ms, quality])  # fmt: skip
    return hashlib.sha256(json.dumps(rows, separators=(",", ":")).encode()).hexdigest()[:16]
