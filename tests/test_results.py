"""The one result type and its one status enum: one spelling, one register value each."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from edge.results import BagResult, ReasonCode, ResultStatus, measured_result


def test_a_status_has_one_spelling_and_one_register_value() -> None:
    assert [(s.slug, s.code) for s in ResultStatus] == [
        ("none", 0),
        ("ok", 1),
        ("rejected", 2),
        ("failed", 3),
    ]
    assert ResultStatus.FAILED == "failed" and f"{ResultStatus.REJECTED}" == "rejected"
    assert ResultStatus.from_slug("failed") is ResultStatus.FAILED
    with pytest.raises(ValueError, match=r"^unknown result status 'error'$"):
        ResultStatus.from_slug("error")  # the spelling `edge measure` used before issue 14


def test_a_result_follows_the_rules_of_a_final_record() -> None:
    with pytest.raises(ValueError, match=r"^an OK result carries no reason code, got no_bag$"):
        BagResult(ResultStatus.OK, ReasonCode.NO_BAG, length_mm=1.0, width_mm=1.0, height_mm=1.0)
    with pytest.raises(ValueError, match=r"^a rejected result needs a reason$"):
        BagResult(ResultStatus.REJECTED)


def test_a_measurement_becomes_its_result() -> None:
    size = SimpleNamespace(length_mm=600.0, width_mm=400.0, height_mm=150.0, volume_l=30.0, quality=None)
    ok = measured_result(ResultStatus.OK, ReasonCode.NONE, "", size, "cap-1")
    assert (ok.status, ok.length_mm, ok.volume_l, ok.capture_id) == (ResultStatus.OK, 600.0, 30.0, "cap-1")
    low = measured_result(ResultStatus.REJECTED, ReasonCode.LOW_CONFIDENCE, "±9 mm", size, "cap-2")
    assert (low.reason, low.length_mm) == (ReasonCode.LOW_CONFIDENCE, None)  # no dimensions unless ok
    unnamed = measured_result(ResultStatus.FAILED, ReasonCode.NONE, "boom", None, "cap-3")
    assert unnamed.reason is ReasonCode.PIPELINE_ERROR
    hollow = measured_result(ResultStatus.OK, ReasonCode.NONE, "", None, "cap-4")
    assert (hollow.status, hollow.reason) == (ResultStatus.FAILED, ReasonCode.PIPELINE_ERROR)
