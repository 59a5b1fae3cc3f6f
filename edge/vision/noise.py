"""How noisy a stereo depth reading is at a range: σ(z) = k·z², and the thresholds that follow it.

Stereo depth comes from disparity, so its noise grows with the square of the range: for a D4xx
σ ≈ z²·σ_d/(f·B) (subpixel disparity noise σ_d, focal length f in pixels, baseline B), about 1 mm
at 0.5 m and 4 mm at 1 m on a D435i at 640×480.  Every band and tolerance the pipeline uses to tell
belt from bag, noise from an edge, is at least a few σ at the range where it is applied, so a
threshold sized for 0.5 m does not cut into noise at 1.2 m.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.vision.stats import median

#: capture.json key under which an imported capture carries its camera's own figure (mm at 1 m).
CAPTURE_KEY = "depth_noise_mm_at_1m"


@dataclass(frozen=True)
class DepthNoise:
    """Depth noise σ(z) = k·z² of one camera; ``k_per_m`` is σ at 1 m, in metres."""

    k_per_m: float

    def sigma_m(self, z_m: float | NDArray[np.floating]) -> Any:
        """1-σ depth noise at range ``z_m`` (m)."""
        return self.k_per_m * np.square(z_m)

    def at_median_range(self, z_m: NDArray[np.floating]) -> float:
        """σ at the median range of a set of points (camera Z), 0 when there are none (the median of
        a regular subsample of 5000: a range to a millimetre is plenty here)."""
        if z_m.size == 0:
            return 0.0
        return float(self.sigma_m(float(median(z_m[:: z_m.size // 5000 + 1]))))


def depth_noise(vision_noise_mm_at_1m: float, capture_extra: dict[str, Any] | None = None) -> DepthNoise:
    """The capture's own noise figure when it carries one (an import measured it), else the config's."""
    value = (capture_extra or {}).get(CAPTURE_KEY)
    if isinstance(value, int | float) and not isinstance(value, bool) and 0.0 < float(value) < 100.0:
        return DepthNoise(float(value) / 1000.0)
    return DepthNoise(vision_noise_mm_at_1m / 1000.0)
