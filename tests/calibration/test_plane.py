from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.calibration.plane import belt_views, solve_plane
from edge.config import StationConfig
from edge.errors import CalibrationError
from edge.vision.capture import read_capture
from edge.vision.plane import BeltPlane


def test_empty_belt_gives_the_belt_plane(empty_captures: list[Path]) -> None:
    cfg = StationConfig()
    rng = np.random.default_rng(0)
    views = [v for c in empty_captures for v in belt_views(read_capture(c), cfg.rig, cfg.vision, rng)]
    cal = solve_plane(views, cfg.vision, rng)
    plane = BeltPlane.from_coeffs(cal.coeffs)
    # The simulated belt is z = 0; every view is levelled first, so the fit must find it.
    assert abs(plane.tilt_about_x_deg) < 0.05
    assert abs(cal.tilt_about_y_deg) < 0.05
    assert abs(plane.d) < 0.0005
    assert cal.rms_mm < 2.5
    assert len(cal.per_view_rms_mm) == 6


def test_a_box_on_the_belt_is_refused(box_captures: list[Path]) -> None:
    cfg = StationConfig.model_validate({"rig": {"radius_m": 0.58, "axis_height_m": 0.07}})
    rng = np.random.default_rng(0)
    views = belt_views(read_capture(box_captures[0]), cfg.rig, cfg.vision, rng)
    with pytest.raises(CalibrationError, match=r"box0: the belt is not empty in the -60 deg view"):
        solve_plane(views, cfg.vision, rng)


def test_no_views_is_an_error() -> None:
    with pytest.raises(CalibrationError, match="no views"):
        solve_plane([], StationConfig().vision, np.random.default_rng(0))
