"""Simulated calibration scenes, rendered once per session: the rig as built differs from the config."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import structlog

from edge.config import StationConfig, config_from_dict
from edge.vision.scene import ReferenceBox
from edge.vision.sim import random_scene, reference_scene, shape_for, write_scene

TRUE_RADIUS_M = 0.58
TRUE_AXIS_HEIGHT_M = 0.07
INJECTED_OFFSETS_DEG = (1.2, -0.8, 0.5)  # at -60, 0, +60 deg
BOX = (300.0, 200.0, 100.0)


@pytest.fixture(scope="session")
def configured() -> StationConfig:
    """What the station believes before calibration: 30 mm short on radius, 20 mm low on the axis."""
    return config_from_dict({"rig": {"radius_m": 0.55, "axis_height_m": 0.05}})


@pytest.fixture(scope="session")
def box_captures(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("box")
    out = []
    for i, (x, y, yaw) in enumerate([(0.0, 0.0, 0.0), (40.0, -30.0, 25.0), (-50.0, 20.0, -40.0)]):
        spec = reference_scene(
            ReferenceBox(*BOX, yaw_deg=yaw, offset_x_mm=x, offset_y_mm=y),
            radius_m=TRUE_RADIUS_M,
            axis_height_m=TRUE_AXIS_HEIGHT_M,
            angle_errors_deg=INJECTED_OFFSETS_DEG,
        )
        out.append(write_scene(root / f"box{i}", spec, seed=10 + i))
    return out


@pytest.fixture(scope="session")
def empty_captures(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("empty")
    out = []
    for i in range(2):
        # The box stands two metres down the belt, out of every view: an empty station.
        spec = reference_scene(
            ReferenceBox(*BOX, offset_x_mm=2000.0),
            radius_m=0.55,
            axis_height_m=0.05,
            angle_errors_deg=(0.7, -0.4, 0.9),
        )
        out.append(write_scene(root / f"empty{i}", spec, seed=20 + i))
    return out


@pytest.fixture(scope="session")
def reference_bag_captures(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[list[Path], tuple[float, float, float]]:
    """Captures of one reference bag (measured by hand = its mesh's extents), read 1 % deep by the camera."""
    root = tmp_path_factory.mktemp("refbag")
    bag = shape_for(260.0, 180.0, 110.0, np.random.default_rng(5))
    out = []
    truth = (0.0, 0.0, 0.0)
    for i, (yaw, x, y) in enumerate([(0.0, 0.0, 0.0), (60.0, -20.0, 15.0)]):
        rng = np.random.default_rng(100 + i)
        spec = random_scene(rng, cut=False, bag=replace(bag, yaw_deg=yaw, offset_x_mm=x, offset_y_mm=y))
        spec = replace(spec, depth_scale_error=0.01, surroundings=replace(spec.surroundings, neighbours=()))
        out.append(write_scene(root / f"ref{i}", spec, seed=100 + i))
        from edge.vision.sim import scene_truth

        t = scene_truth(spec)
        truth = (t["length_mm"], t["width_mm"], t["height_mm"])
    return out, truth


@pytest.fixture(autouse=True)
def _fresh_logging() -> Iterator[None]:
    # A CLI command under CliRunner configures structlog onto a stream that is closed afterwards.
    structlog.reset_defaults()
    yield
    structlog.reset_defaults()
