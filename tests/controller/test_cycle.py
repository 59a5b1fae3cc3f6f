"""The cycle runner's bookkeeping, pure: what the journal records for a bag, and which counter it adds
to.  (The runner itself is driven in tests/controller/test_station.py.)"""

from __future__ import annotations

from edge.controller import sequencer as sq
from edge.controller.cycle import COUNTER_FOR, journal_outcome
from edge.results import BagResult, DimensionQuality, Evidence, Quality, ReasonCode, ResultStatus

QUALITY = Quality(
    DimensionQuality(Evidence.SEEN_FACE, 1.25),
    DimensionQuality(Evidence.FREE_SPACE, 2.5),
    DimensionQuality(Evidence.MODEL, 4.75),
)
MEASURED = BagResult(
    ResultStatus.OK,
    ReasonCode.NONE,
    "",
    length_mm=300.123,
    width_mm=200.456,
    height_mm=100.789,
    volume_l=6.06061,
    quality=QUALITY,
)


def test_an_ok_bag_is_journalled_with_its_rounded_dimensions() -> None:
    cmd = sq.JournalResult(12, ResultStatus.OK, ReasonCode.NONE, "")
    out = journal_outcome(cmd, MEASURED, 9001)
    assert (out.length_mm, out.width_mm, out.height_mm, out.volume_l) == (300.12, 200.46, 100.79, 6.061)
    assert out.cycle_time_ms == 9001 and out.capture_id == "bag-00000012" and out.quality == QUALITY


def test_a_rejection_keeps_the_quality_but_no_dimensions() -> None:
    cmd = sq.JournalResult(3, ResultStatus.REJECTED, ReasonCode.LOW_CONFIDENCE, "width ±9 mm")
    out = journal_outcome(cmd, MEASURED, 100)
    assert (out.length_mm, out.width_mm, out.height_mm, out.volume_l) == (None, None, None, None)
    assert out.quality == QUALITY and out.reason is ReasonCode.LOW_CONFIDENCE and out.message == "width ±9 mm"


def test_a_failure_before_measuring_has_neither() -> None:
    cmd = sq.JournalResult(4, ResultStatus.FAILED, ReasonCode.INTERLOCK, "interlocks open")
    out = journal_outcome(cmd, None, 100)
    assert out.length_mm is None and out.quality is None and out.status is ResultStatus.FAILED


def test_only_ok_and_rejected_have_their_own_counter() -> None:
    assert COUNTER_FOR == {ResultStatus.OK: "ok", ResultStatus.REJECTED: "rejected"}  # the rest: failed
