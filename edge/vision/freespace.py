"""What each view saw of the belt beyond the bag: the inputs of the free-space bound on the ends of
the bag no camera saw (`edge.vision.dimensions.FreeSpace`), and the rays to its points."""

from __future__ import annotations

import numpy as np

from edge.vision.dimensions import FreeSpace
from edge.vision.frames import ViewPoints
from edge.vision.fuse import FusedCloud
from edge.vision.noise import DepthNoise
from edge.vision.plane import BeltPlane
from edge.vision.rows import rows


def viewing_rays(
    cloud: FusedCloud, views: list[ViewPoints], sel: np.ndarray, points: np.ndarray | None = None
) -> np.ndarray:
    """Unit rays from each selected point's camera to the point (world frame).  ``sel``: the points'
    indices in the cloud, ascending; ``points`` are those points when the caller has already gathered
    them (``rows(cloud.points, sel)``)."""
    d = np.array(rows(cloud.points, sel) if points is None else points, np.float64)  # a copy: changed below
    # The views are stacked in order, so each view's points are one run of the ascending indices.
    ends = np.searchsorted(sel, cloud.starts)
    for i, view in enumerate(views):
        d[ends[i] : ends[i + 1]] -= view.camera_to_world[:3, 3]
    # The norm column by column: np.linalg.norm's sum of the three squares, in its order, ~4× faster.
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    length = np.sqrt(dx * dx + dy * dy + dz * dz)
    out: np.ndarray = d / np.maximum(length, 1e-9)[:, None]
    return out


def free_space(
    views: list[ViewPoints],
    cloud: FusedCloud,
    height: np.ndarray,
    plane: BeltPlane,
    baseline_m: float,
    belt_band_m: float = 0.006,
    noise: DepthNoise | None = None,
) -> list[FreeSpace]:
    """Per view, the belt it saw and where its imagers were, for the free-space bound on the bag's ends."""
    out = []
    # Every other belt point is plenty for a 1st-percentile bound, at half the cost.
    belt_idx = np.flatnonzero(np.abs(height) < max(0.006, belt_band_m))[::2]
    ends = np.searchsorted(belt_idx, cloud.starts)  # the views are stacked in order: one run each
    for i, view in enumerate(views):
        idx = belt_idx[ends[i] : ends[i + 1]]
        pose = view.camera_to_world
        left = pose[:3, 3]
        right = left + pose[:3, 0] * baseline_m
        imagers = np.stack([left, right])
        imagers[:, 2] = plane.height_m(imagers)
        belt_sigma = noise.at_median_range(cloud.range_m[idx]) if noise is not None else 0.0
        # A view of the gathered rows' XY, not a copy: `_near_free_space` reads it column by column.
        out.append(FreeSpace(rows(cloud.points, idx)[:, :2], imagers, belt_sigma, height[idx]))
    return out
