"""The benchmarks' shared pieces: the results digest that says two soaks measured alike."""

from __future__ import annotations

import dataclasses

from edge.controller.bench_common import results_digest
from edge.controller.record import Record
from edge.results import BagResult, DimensionQuality, Evidence, Quality, ReasonCode, ResultStatus


def _quality(width_sigma: float = 2.5, evidence: Evidence = Evidence.FREE_SPACE) -> Quality:
    return Quality(
        DimensionQuality(Evidence.SEEN_FACE, 1.2),
        DimensionQuality(evidence, width_sigma),
        DimensionQuality(Evidence.SEEN_FACE, 0.6),
    )


def _records() -> list[Record]:
    ok = BagResult(ResultStatus.OK, length_mm=552.67, width_mm=435.67, height_mm=215.99, volume_l=41.5,
                   cycle_time_ms=11457, capture_id="bag-1", quality=_quality())  # fmt: skip
    low = BagResult(ResultStatus.REJECTED, ReasonCode.LOW_CONFIDENCE, "width is known only to ±7.4 mm",
                    cycle_time_ms=11477, quality=_quality(7.4))  # fmt: skip
    failed = BagResult(ResultStatus.FAILED, ReasonCode.CAMERA_TIMEOUT, "no frame", cycle_time_ms=30200)
    return [
        Record(1, "2026-12-25T13:30:01.659+00:00", "modbus", "2026-12-25T13:30:03.336+00:00", result=ok),
        Record(2, "2026-12-25T13:30:03.449+00:00", "modbus", result=low),
        Record(3, "2026-12-25T13:30:05.000+00:00", "modbus", result=failed),
        Record(4, "2026-12-25T13:30:07.000+00:00", "modbus"),  # pending
    ]


def test_the_same_results_at_other_wall_times_give_the_same_digest() -> None:
    a = _records()
    b = [
        dataclasses.replace(r, arrived_at="2027-01-01T00:00:00+00:00", finished_at=None, acked_at="x")
        for r in a
    ]
    digest = results_digest(a)
    assert len(digest) == 16 and int(digest, 16) >= 0
    assert results_digest(b) == digest
    # The last bits of a sigma (numpy's sums and the arrays' alignment) do not count; a micrometre does.
    wobble = dataclasses.replace(a[0], result=dataclasses.replace(a[0].result, quality=_quality(2.5 + 1e-12)))
    assert results_digest([wobble, *a[1:]]) == digest


def test_each_measured_thing_changes_the_digest() -> None:
    a = _records()
    digest = results_digest(a)
    ok = a[0].result
    assert ok is not None
    changed = [
        dataclasses.replace(ok, length_mm=552.68),
        dataclasses.replace(ok, volume_l=41.6),
        dataclasses.replace(ok, cycle_time_ms=11458),
        dataclasses.replace(ok, quality=_quality(2.502)),
        dataclasses.replace(ok, quality=_quality(evidence=Evidence.SEEN_FACE)),
        BagResult(ResultStatus.REJECTED, ReasonCode.LOW_CONFIDENCE, cycle_time_ms=11457, quality=_quality()),
    ]
    seen = {digest}
    for result in changed:
        d = results_digest([dataclasses.replace(a[0], result=result), *a[1:]])
        assert d not in seen, result
        seen.add(d)
    assert results_digest(a[:3]) != digest  # a record fewer
    assert results_digest(a[1:] + a[:1]) != digest  # another order
    assert results_digest([]) != digest
