from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.calibration.rig import angle_key, area_centroid, observe_capture, solve_rig
from edge.config import StationConfig
from edge.errors import CalibrationError
from edge.vision.capture import read_capture
from tests.calibration.conftest import INJECTED_OFFSETS_DEG, TRUE_AXIS_HEIGHT_M, TRUE_RADIUS_M

OFFSET_TOLERANCE_DEG = 0.05
LENGTH_TOLERANCE_M = 0.003


@pytest.fixture(scope="module")
def solved(box_captures: list[Path], configured: StationConfig):  # type: ignore[no-untyped-def]
    obs = [observe_capture(read_capture(c), configured.rig, configured.vision) for c in box_captures]
    return solve_rig(obs)


def test_recovers_injected_angle_offsets(solved) -> None:  # type: ignore[no-untyped-def]
    for nominal, injected in zip((-60.0, 0.0, 60.0), INJECTED_OFFSETS_DEG, strict=True):
        assert solved.angle_offsets_deg[angle_key(nominal)] == pytest.approx(
            injected, abs=OFFSET_TOLERANCE_DEG
        )


def test_recovers_radius_and_axis_height(solved) -> None:  # type: ignore[no-untyped-def]
    assert solved.radius_m == pytest.approx(TRUE_RADIUS_M, abs=LENGTH_TOLERANCE_M)
    assert solved.axis_height_m == pytest.approx(TRUE_AXIS_HEIGHT_M, abs=LENGTH_TOLERANCE_M)


def test_residuals_are_small_when_the_model_fits(solved) -> None:  # type: ignore[no-untyped-def]
    assert solved.residuals["belt_distance_rms_mm"] < 1.0
    assert solved.residuals["top_y_rms_mm"] < 4.0
    assert solved.residuals["camera_tilt_x_max_deg"] < 0.1
    assert solved.captures == 3
    assert len(solved.box_y_m) == 3


def test_a_single_view_cannot_give_the_radius(box_captures: list[Path], configured: StationConfig) -> None:
    cap = read_capture(box_captures[0])
    cap.frames = [f for f in cap.frames if f.angle_deg == 0.0]
    obs = observe_capture(cap, configured.rig, configured.vision)
    with pytest.raises(CalibrationError, match="needs views at two or more rail angles"):
        solve_rig([obs])


def test_empty_belt_is_refused_naming_the_view(empty_captures: list[Path], configured: StationConfig) -> None:
    with pytest.raises(CalibrationError, match=r"empty0: view at -60 deg: no reference object on the belt"):
        observe_capture(read_capture(empty_captures[0]), configured.rig, configured.vision)


def test_no_captures_is_an_error() -> None:
    with pytest.raises(CalibrationError, match="no captures"):
        solve_rig([])


def test_area_centroid_ignores_point_density() -> None:
    rng = np.random.default_rng(0)
    # A 100 × 60 mm rectangle centred at (10, -5) mm, sampled ten times denser on one half.
    x = np.concatenate([rng.uniform(-0.04, 0.06, 20000), rng.uniform(0.01, 0.06, 20000 * 9)])
    y = rng.uniform(-0.035, 0.025, x.size)
    cx, cy = area_centroid(x, y)
    assert cx == pytest.approx(0.010, abs=0.002)
    assert cy == pytest.approx(-0.005, abs=0.002)
    assert float(x.mean()) > 0.025  # the plain mean would be far off
