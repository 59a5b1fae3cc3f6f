"""The accuracy bench's bookkeeping: statistics, calibration, range bands, the gate sweep, the summary."""

from __future__ import annotations

import numpy as np
import pytest

from edge.results import DimensionQuality, Evidence, Quality, ReasonCode
from edge.vision.bench import (
    GATE_SWEEP_MM,
    RANGE_BANDS_M,
    Case,
    CaseResult,
    band_bag,
    band_of,
    calibration_stats,
    dimension_stats,
    framing_limit_mm,
    gate_sweep,
    orientation_of,
    summarise,
)
from edge.vision.sim import radius_for

TRUTH = {"length_mm": 400.0, "width_mm": 300.0, "height_mm": 150.0, "yaw_deg": 30.0, "radius_m": 0.6}


Triple = tuple[float, float, float]


def result(name: str, errors_mm: Triple, sigma_mm: Triple, *, status: str = "ok") -> CaseResult:
    est = {d: TRUTH[f"{d}_mm"] + e for d, e in zip(("length", "width", "height"), errors_mm, strict=True)}
    q = Quality(*(DimensionQuality(Evidence.FREE_SPACE, s) for s in sigma_mm))
    reason = "" if status == "ok" else ReasonCode.LOW_CONFIDENCE.slug
    return CaseResult(
        Case(name, 0, False), status, reason, dict(TRUTH),
        measured=dict(est) if status == "ok" else {}, quality=q, estimate=est,
    )  # fmt: skip


def test_dimension_stats_follow_the_papers_definitions() -> None:
    st = dimension_stats([(100.0, 102.0), (200.0, 196.0)])
    assert st["n"] == 2
    assert st["accuracy_pct"] == pytest.approx(100 - (2.0 + 2.0) / 2)  # 98 % and 98 %
    assert st["rmse_mm"] == pytest.approx(np.sqrt((4 + 16) / 2))
    assert st["max_residual_mm"] == 4.0
    assert st["bias_mm"] == pytest.approx(-1.0)
    assert dimension_stats([]) == {"n": 0}


def test_calibration_counts_residuals_within_one_and_two_sigma() -> None:
    c = calibration_stats([(0.5, 1.0), (-1.5, 1.0), (3.0, 1.0), (1.0, 1.0)])
    assert c["within_1_sigma"] == 0.5  # 0.5 and 1.0 (on the bound counts)
    assert c["within_2_sigma"] == 0.75
    assert c["median_sigma_mm"] == 1.0
    assert calibration_stats([]) == {"n": 0}


def test_bands_and_orientations_are_named_by_their_edges() -> None:
    assert [band_of(r) for r in (0.5, 0.8, 1.2)] == ["0.50-0.75 m", "0.75-1.00 m", "1.00-1.20 m"]
    assert band_of(1.5) == "outside the bands"
    names = [orientation_of(y) for y in (5.0, 45.0, 85.0, -88.0)]
    assert names == ["along_x", "diagonal", "across_x", "across_x"]


@pytest.mark.parametrize("band", RANGE_BANDS_M)
def test_band_bags_fit_the_band_and_the_rig_frames_them(band: tuple[float, float]) -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        bag, radius = band_bag(rng, band)
        assert band[0] <= radius <= band[1]
        assert radius >= radius_for(bag) - 1e-9
        assert max(bag.length_mm, 1.3 * bag.width_mm) <= framing_limit_mm(band[1]) + 1e-6
        assert bag.length_mm <= 650.0 and bag.width_mm <= 450.0 and bag.height_mm <= 250.0


def test_the_gate_sweep_publishes_what_each_limit_lets_through() -> None:
    rs = [
        result("a", (1.0, -1.0, 0.5), (2.0, 2.0, 1.0)),
        result("b", (-3.0, 2.0, 0.5), (4.5, 3.0, 1.0)),
        result("c", (9.0, 1.0, 0.2), (7.0, 3.0, 1.0), status="rejected"),  # low_confidence, with its estimate
    ]
    rows = {g["max_uncertainty_mm"]: g for g in gate_sweep(rs)}
    assert set(rows) == set(GATE_SWEEP_MM)
    assert rows[3.0]["published"] == 1 and rows[3.0]["length"]["max_residual_mm"] == 1.0
    assert rows[5.0]["published"] == 2 and rows[5.0]["length"]["max_residual_mm"] == 3.0
    assert rows[8.0]["published"] == 3 and rows[8.0]["length"]["max_residual_mm"] == 9.0
    assert rows[None]["yield"] == 1.0
    nothing = [result("d", (1.0, 1.0, 1.0), (9.0, 9.0, 9.0), status="rejected")]
    assert {g["max_uncertainty_mm"]: g["published"] for g in gate_sweep(nothing)}[3.0] == 0


def test_the_summary_counts_yield_and_keeps_the_gated_estimates() -> None:
    rs = [
        result("a", (1.0, -1.0, 0.5), (2.0, 2.0, 1.0)),
        result("c", (9.0, 1.0, 0.2), (7.0, 3.0, 1.0), status="rejected"),
    ]
    s = summarise(rs, (-60.0, 0.0, 60.0))
    assert (s["measured_ok"], s["measurable"], s["yield"]) == (1, 2, 0.5)
    assert s["low_confidence"] == ["c"] and s["wrongly_rejected"] == []
    assert s["calibration"]["length"]["n"] == 2  # the gated bag counts for calibration
    assert s["calibration_published"]["length"]["n"] == 1
    gated = next(c for c in s["per_case"] if c["name"] == "c")
    assert gated["estimate_length_mm"] == 409.0 and "length_mm" not in gated
