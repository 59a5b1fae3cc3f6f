"""The stages on the fused cloud, as pure functions: the belt plane, whether the bag is misplaced or
cut off, its dimensions, and the gates a measured bag must pass (limits, uncertainty).  Each check
gives a `Rejection` (why, and what was measured by then) or None; `edge.vision.pipeline.finish`
runs them in order and times them."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.results import Quality, ReasonCode
from edge.vision.config import ScaleSection, VisionSection
from edge.vision.dimensions import BagDimensions, measure_dimensions
from edge.vision.frames import ViewPoints
from edge.vision.freespace import free_space, viewing_rays
from edge.vision.fuse import FusedCloud
from edge.vision.noise import DepthNoise
from edge.vision.plane import BeltPlane, ransac_plane
from edge.vision.rows import rows
from edge.vision.segment import Grid, Segmentation, point_spacing_m
from edge.vision.stats import median

# Bag points the dimension stage works on (a regular subsample beyond).  60 000 until 2026-12-24;
# 30 000 measured alike (`edge bench accuracy`: L/W/H accuracy within 0.01 %, RMSE within 0.05 mm,
# 120 ok instead of 119, the real clouds unchanged) in 4 ms less; 20 000 let the length's RMSE
# grow by 0.13 mm (docs/benchmarks.md).
DIMENSION_MAX_POINTS = 30_000
REFERENCE_PIXELS = 640 * 480  # the view `vision.min_bag_points` is stated for


def min_bag_points_for(min_bag_points: int, width: int, height: int) -> int:
    """`vision.min_bag_points`, stated for a 640×480 view, scaled to a view of another resolution."""
    return max(50, round(min_bag_points * width * height / REFERENCE_PIXELS))


def robust_sigma(values: np.ndarray, max_samples: int = 20_000) -> float:
    """1.4826 × the median absolute deviation: a standard deviation that outliers do not inflate
    (on a regular subsample of ``max_samples`` when there are more)."""
    if values.size < 10:
        return 0.0
    v = values[:: values.size // max_samples + 1]
    return float(1.4826 * median(np.abs(v - median(v))))


BAND_CUT_ROWS = 0.15  # of the bag's image rows: fewer touching the left no-data band is a hole, not a cut


def cut_by_image_edge(view: ViewPoints, bag_sel: np.ndarray, width: int, height: int, margin: int) -> bool:
    """Whether the bag's pixels reach the image border, or run into the left no-data band.

    The band test is per image row: the bag's leftmost pixel in that row sits at the row's first pixel
    with data.  A D4xx's band does that over a stretch of rows; a hole or a stereo shadow that happens
    to reach the image's left edge does it in a few, so it takes `BAND_CUT_ROWS` of the bag's rows."""
    u, v = view.u[bag_sel], view.v[bag_sel]
    if u.size == 0:
        return False
    if (
        min(int(u.min()), int(v.min())) < margin
        or int(u.max()) >= width - margin
        or int(v.max()) >= height - margin
    ):
        return True
    first_u = np.full(height, width, u.dtype)  # u's own type: `ufunc.at` is ~20× slower when it casts
    np.minimum.at(first_u, v, u)
    rows = np.nonzero(first_u < width)[0]
    touching = first_u[rows] < view.left_limit[rows] + margin
    return int(touching.sum()) >= max(3, int(np.ceil(BAND_CUT_ROWS * rows.size)))


def belt_tolerance_m(configured_m: float, sigma_m: float) -> float:
    """The belt's inlier band: the configured one, or 2.5 σ of the depth noise where the belt is seen."""
    return max(configured_m, 2.5 * sigma_m)


@dataclass(frozen=True)
class Rejection:
    """Why a stage refused the bag, and what it had measured by then."""

    reason: ReasonCode
    message: str
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Belt:
    """The belt plane, every fused point's height above it, and the belt's noise."""

    plane: BeltPlane
    height: NDArray[np.floating]
    tolerance_m: float
    sigma_m: float

    @property
    def band_m(self) -> float:
        """How near the belt a point is taken as the belt seen."""
        return max(2.0 * self.sigma_m, self.tolerance_m)


def belt_plane(cloud: FusedCloud, vc: VisionSection, noise: DepthNoise, rng: np.random.Generator) -> Belt:
    near = np.abs(cloud.points[:, 2]) < vc.belt_search_band_m
    tolerance = belt_tolerance_m(vc.plane_tolerance_m, noise.at_median_range(cloud.range_m[near]))
    if vc.belt_plane == "calibrated" and vc.belt_plane_coeffs is not None:
        plane = BeltPlane.from_coeffs(vc.belt_plane_coeffs)
    else:
        plane = ransac_plane(cloud.points, tolerance, rng, among=np.flatnonzero(near))
    height = plane.height_m(cloud.points)
    return Belt(plane, height, tolerance, robust_sigma(height[near & (np.abs(height) < 3.0 * tolerance)]))


def misplaced(
    seg: Segmentation,
    seg_cell_m: float,
    grid: Grid,
    cloud: FusedCloud,
    top: ViewPoints,
    top_index: int,
    intr: Any,
    vc: VisionSection,
) -> Rejection | None:
    """No bag covers the station centre, but one is cut by the edge of the station region or of the
    top view: it is the bag under test, misplaced, rather than an empty station."""
    edge_band = 2.0 * seg_cell_m
    for obj in seg.others or []:
        xy = cloud.points[obj, :2]
        off_region = bool(
            np.any(np.abs(xy[:, 0]) > grid.half_length_m - edge_band)
            | np.any(np.abs(xy[:, 1]) > grid.half_width_m - edge_band)
        )
        if off_region or cut_by_image_edge(
            top, obj[cloud.of_view(top_index)], intr.width, intr.height, vc.edge_margin_px
        ):
            return Rejection(
                ReasonCode.BAG_PARTIAL,
                "the bag is off the station centre and cut off at the edge of the "
                f"{top.angle_deg:g} deg view",
            )
    return None


def bag_refused(
    bag: NDArray[np.bool_], cloud: FusedCloud, top: ViewPoints, top_index: int, intr: Any, vc: VisionSection
) -> Rejection | None:
    """The isolated bag cut by the top view's edge, or with too few points to measure."""
    n_bag = int(bag.sum())
    if cut_by_image_edge(top, bag[cloud.of_view(top_index)], intr.width, intr.height, vc.edge_margin_px):
        return Rejection(
            ReasonCode.BAG_PARTIAL,
            f"the bag is cut off at the edge of the {top.angle_deg:g} deg view",
            {"bag_points": n_bag},
        )
    need = min_bag_points_for(vc.min_bag_points, intr.width, intr.height)
    if n_bag < need:
        return Rejection(
            ReasonCode.TOO_FEW_POINTS,
            f"{n_bag} points on the bag (need {need} at {intr.width}×{intr.height})",
            {"bag_points": n_bag},
        )
    return None


def bag_dimensions(
    cloud: FusedCloud,
    views: list[ViewPoints],
    belt: Belt,
    bag: NDArray[np.bool_],
    grid: Grid,
    vc: VisionSection,
    noise: DepthNoise,
) -> BagDimensions:
    """The bag's dimensions, scaled.  Dense views put ~100 k points on a bag; the sides' statistics
    are noise-limited long before that, so a regular subsample measures alike at a fraction of the
    cost (sparse data: all)."""
    free = free_space(views, cloud, belt.height, belt.plane, vc.stereo_baseline_m, belt.band_m, noise)
    idx = np.flatnonzero(bag)
    bag_xyz = rows(cloud.points, idx)
    spacing = point_spacing_m(bag_xyz[:, :2])
    step = idx.size // DIMENSION_MAX_POINTS + 1
    if step > 1:
        idx, bag_xyz = idx[::step], np.ascontiguousarray(bag_xyz[::step])
    dims = measure_dimensions(
        bag_xyz,
        belt.height[idx],
        grid,
        vc.shoulder_model,
        free,
        sigma_pt=noise.sigma_m(cloud.range_m[idx]),
        rays=viewing_rays(cloud, views, idx, bag_xyz),
        spacing_m=spacing,
        shape=vc.bag_shape,
    )
    return apply_scale(dims, vc.scale)


def gate(dims: BagDimensions, vc: VisionSection, n_bag: int) -> Rejection | None:
    """A size outside the configured limits, or a dimension known less well than the configured σ."""
    lim = vc.limits
    extra = {"dims": dims, "bag_points": n_bag}
    for name, val, lo, hi in (
        ("length", dims.length_mm, lim.min_length_mm, lim.max_length_mm),
        ("width", dims.width_mm, lim.min_width_mm, lim.max_width_mm),
        ("height", dims.height_mm, lim.min_height_mm, lim.max_height_mm),
    ):
        if not lo <= val <= hi:
            return Rejection(
                ReasonCode.SIZE_OUT_OF_LIMITS,
                f"{name} {val:.1f} mm is outside the configured {lo:g}..{hi:g} mm",
                extra,
            )
    for name, q in () if dims.quality is None else dims.quality:
        if q.uncertainty_mm > vc.max_uncertainty_mm:
            return Rejection(
                ReasonCode.LOW_CONFIDENCE,
                f"{name} is known only to ±{q.uncertainty_mm:.1f} mm (1 sigma, from {q.evidence.slug}); "
                f"the configured limit is {vc.max_uncertainty_mm:g} mm",
                extra,
            )
    return None


def apply_scale(dims: BagDimensions, scale: ScaleSection) -> BagDimensions:
    """Dimensions with the calibrated per-axis factors applied (unchanged when uncalibrated)."""
    if scale.is_identity:
        return dims
    quality = dims.quality
    if quality is not None:
        quality = Quality(
            *(
                replace(q, uncertainty_mm=q.uncertainty_mm * f)
                for (_, q), f in zip(quality, (scale.length, scale.width, scale.height), strict=True)
            )
        )
    return replace(
        dims,
        length_mm=dims.length_mm * scale.length,
        width_mm=dims.width_mm * scale.width,
        height_mm=dims.height_mm * scale.height,
        volume_l=dims.volume_l * scale.length * scale.width * scale.height,
        quality=quality,
    )
