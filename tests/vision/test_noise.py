"""The depth-noise model: σ(z) = k·z², from the capture when it carries its own figure."""

from __future__ import annotations

import numpy as np
import pytest

from edge.vision.fused import belt_tolerance_m, robust_sigma
from edge.vision.noise import CAPTURE_KEY, DepthNoise, depth_noise


def test_noise_grows_with_the_square_of_the_range() -> None:
    n = DepthNoise(0.0042)
    assert n.sigma_m(1.0) == pytest.approx(0.0042)
    assert n.sigma_m(0.5) == pytest.approx(0.00105)
    assert n.at_median_range(np.array([0.5, 1.0, 2.0])) == pytest.approx(0.0042)
    assert n.at_median_range(np.array([])) == 0.0


@pytest.mark.parametrize(
    ("extra", "k"),
    [({}, 0.0042), ({CAPTURE_KEY: 9.5}, 0.0095), ({CAPTURE_KEY: "9"}, 0.0042), ({CAPTURE_KEY: -1}, 0.0042),
     ({CAPTURE_KEY: True}, 0.0042), ({CAPTURE_KEY: 1e9}, 0.0042), (None, 0.0042)],
)  # fmt: skip
def test_a_capture_carries_its_own_noise_figure_and_nonsense_falls_back(extra: dict | None, k: float) -> None:
    assert depth_noise(4.2, extra).k_per_m == pytest.approx(k)


def test_the_belt_band_follows_the_noise_at_long_range() -> None:
    assert belt_tolerance_m(0.004, 0.001) == 0.004  # near: the configured band
    assert belt_tolerance_m(0.004, 0.006) == pytest.approx(0.015)  # 1.2 m: 2.5 σ
    rng = np.random.default_rng(0)
    v = rng.normal(0.0, 0.003, 50_000)
    v[:500] = 1.0  # outliers do not inflate it
    assert robust_sigma(v) == pytest.approx(0.003, rel=0.05)
    assert robust_sigma(np.zeros(3)) == 0.0
