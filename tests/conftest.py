"""Shared test helpers: small rendered scenes, cached per session because rendering takes a moment."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import structlog

from edge.vision.capture import Capture
from edge.vision.sim import SceneSpec, random_scene, scene_truth, shape_for, simulate_capture

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(autouse=True)
def _structlog_as_it_was() -> Iterator[None]:
    """Each test starts from structlog's defaults: a CLI command run in a test configures logging for
    the process (e.g. at level warning), and `structlog.testing.capture_logs` in a later test would
    then miss its info lines."""
    yield
    structlog.reset_defaults()


@lru_cache(maxsize=32)
def rendered(
    length_mm: float, width_mm: float, height_mm: float, yaw_deg: float, seed: int = 1, cut: bool = False
) -> tuple[SceneSpec, Capture, dict[str, float]]:
    """A rendered scene of a bag of the given size and yaw, with its truth."""
    rng = np.random.default_rng(seed)
    bag = replace(shape_for(length_mm, width_mm, height_mm, rng), yaw_deg=yaw_deg)
    spec = random_scene(rng, cut=cut, bag=None if cut else bag)
    capture = simulate_capture(spec, rng)
    return spec, capture, scene_truth(spec)
