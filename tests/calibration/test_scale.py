from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from edge.calibration.scale import ReferenceSize, parse_reference, solve_scale
from edge.config import StationConfig, measure_settings
from edge.errors import CalibrationError
from edge.vision.capture import read_capture
from edge.vision.config import ScaleSection
from edge.vision.fused import apply_scale
from edge.vision.pipeline import measure_capture


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("300x200x100", (300.0, 200.0, 100.0)),
        ("200 × 300 × 100", (300.0, 200.0, 100.0)),  # L ≥ W by definition
        ("250.5X180X90", (250.5, 180.0, 90.0)),
    ],
)
def test_parse_reference(text: str, expected: tuple[float, float, float]) -> None:
    assert parse_reference(text).as_tuple() == expected


@pytest.mark.parametrize("text", ["300x200", "axbxc", "300x200x0", "300x200x1e9", "nan x 1 x 2"])
def test_bad_reference_names_the_option(text: str) -> None:
    with pytest.raises(CalibrationError, match=r"--reference .*: expected LxWxH in mm"):
        parse_reference(text)


def test_factors_remove_a_known_bias() -> None:
    ref = ReferenceSize(300.0, 200.0, 100.0)
    # A pipeline reading 2 % long, 1 % narrow and 3 mm high, with ±1 mm scatter.
    measured = [("a", 307.0, 197.0, 103.5), ("b", 305.0, 199.0, 102.5), ("c", 306.0, 198.0, 103.0)]
    cal = solve_scale(measured, ref)
    assert cal.factors["length"] == pytest.approx(300.0 / 306.0, rel=1e-4)
    assert cal.before["length"]["bias_mm"] == pytest.approx(6.0)
    assert abs(cal.after["length"]["bias_mm"]) < 0.05
    for axis in ("length", "width", "height"):
        assert cal.after[axis]["rmse_mm"] < cal.before[axis]["rmse_mm"]
    assert cal.measured[0]["length_error_before_mm"] == 7.0


def test_implausible_factor_points_at_the_reference() -> None:
    with pytest.raises(CalibrationError, match=r"the length factor would be 1\.500.*check --reference"):
        solve_scale([("a", 200.0, 200.0, 100.0)], ReferenceSize(300.0, 200.0, 100.0))


def test_nothing_measured_is_an_error() -> None:
    with pytest.raises(CalibrationError, match="no capture of the reference could be measured"):
        solve_scale([], ReferenceSize(300.0, 200.0, 100.0))


def test_pipeline_applies_the_configured_scale(
    reference_bag_captures: tuple[list[Path], tuple[float, ...]],
) -> None:
    cap = read_capture(reference_bag_captures[0][0])
    base = StationConfig()
    raw = measure_capture(cap, measure_settings(base))
    scaled_cfg = base.model_copy(
        update={
            "vision": base.vision.model_copy(
                update={"scale": ScaleSection(length=1.1, width=0.9, height=1.05)}
            )
        }
    )
    scaled = measure_capture(cap, measure_settings(scaled_cfg))
    assert raw.dims is not None and scaled.dims is not None
    assert scaled.dims.length_mm == pytest.approx(raw.dims.length_mm * 1.1)
    assert scaled.dims.width_mm == pytest.approx(raw.dims.width_mm * 0.9)
    assert scaled.dims.height_mm == pytest.approx(raw.dims.height_mm * 1.05)
    assert scaled.dims.volume_l == pytest.approx(raw.dims.volume_l * 1.1 * 0.9 * 1.05)


def test_identity_scale_leaves_dimensions_alone() -> None:
    from edge.vision.dimensions import BagDimensions

    d = BagDimensions(300.0, 200.0, 100.0, 5.0, 0.0, (0.0, 0.0), (), (0.0, 0.0, 0.0, 0.0))
    assert apply_scale(d, ScaleSection()) is d
    assert apply_scale(d, ScaleSection(height=1.1)) == replace(d, height_mm=110.00000000000001, volume_l=5.5)
