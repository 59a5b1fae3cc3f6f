"""The stages on the fused cloud (edge.vision.fused), alone: the checks and gates a bag passes."""

from __future__ import annotations

import numpy as np

from edge.results import DimensionQuality, Evidence, Quality, ReasonCode
from edge.vision.config import VisionSection
from edge.vision.dimensions import BagDimensions
from edge.vision.frames import ViewPoints
from edge.vision.fused import cut_by_image_edge, gate, min_bag_points_for


def _dims(length: float, width: float, height: float, sigma_mm: float = 1.0) -> BagDimensions:
    q = DimensionQuality(Evidence.SEEN_FACE, sigma_mm)
    return BagDimensions(
        length, width, height, 1.0, 0.0, (0.0, 0.0), (), (0.0, 0.0, 0.0, 0.0), Quality(q, q, q)
    )


def test_the_gates_pass_a_bag_in_limits_and_known_well_enough() -> None:
    assert gate(_dims(300.0, 200.0, 100.0), VisionSection(), 5000) is None


def test_a_size_outside_the_limits_is_refused_naming_the_dimension_and_the_limits() -> None:
    vc = VisionSection()
    r = gate(_dims(300.0, 20.0, 100.0), vc, 5000)
    assert r is not None and r.reason is ReasonCode.SIZE_OUT_OF_LIMITS
    lo, hi = vc.limits.min_width_mm, vc.limits.max_width_mm
    assert r.message == f"width 20.0 mm is outside the configured {lo:g}..{hi:g} mm"
    assert r.extra["bag_points"] == 5000 and r.extra["dims"].width_mm == 20.0


def test_a_dimension_known_worse_than_the_limit_is_low_confidence() -> None:
    vc = VisionSection(max_uncertainty_mm=5.0)
    r = gate(_dims(300.0, 200.0, 100.0, sigma_mm=6.5), vc, 5000)
    assert r is not None and r.reason is ReasonCode.LOW_CONFIDENCE
    assert r.message.startswith("length is known only to ±6.5 mm (1 sigma, from seen_face)")
    assert gate(_dims(300.0, 200.0, 100.0, sigma_mm=5.0), vc, 5000) is None  # at the limit: published


def test_the_point_count_needed_follows_the_resolution() -> None:
    assert min_bag_points_for(3000, 640, 480) == 3000
    assert min_bag_points_for(3000, 320, 240) == 750
    assert min_bag_points_for(3000, 64, 48) == 50  # never below 50


def test_a_few_rows_reaching_the_left_band_are_a_hole_not_a_cut() -> None:
    def view(rows_reaching_the_bag: int) -> ViewPoints:
        v, u = np.mgrid[100:200, 0:200]
        u = u.ravel() + 60
        v = v.ravel()
        left = np.full(480, 20, np.int32)
        left[100 : 100 + rows_reaching_the_bag] = 58
        n = u.size
        return ViewPoints(
            0.0,
            np.zeros((n, 3)),
            np.zeros((n, 3)),
            u.astype(np.int32),
            v.astype(np.int32),
            left,
            [],
            np.eye(4),
        )

    bag = np.ones(100 * 200, bool)
    # The bag starts at column 60 in every row; the band ends at column 20 except where a shadow
    # reaches the bag in 4 rows (a hole), or in 40 rows (the band itself runs into the bag).
    assert not cut_by_image_edge(view(4), bag, 640, 480, 4)
    assert cut_by_image_edge(view(40), bag, 640, 480, 4)


def test_each_views_points_are_its_slice_of_the_fused_cloud() -> None:
    from edge.vision.fuse import fuse

    rng = np.random.default_rng(0)
    views = []
    for angle, n in ((-60.0, 7), (0.0, 0), (60.0, 12)):
        pts = rng.normal(size=(n, 3)).astype(np.float32)
        px = np.arange(n, dtype=np.int32)
        views.append(ViewPoints(angle, pts, pts.copy(), px, px, np.zeros(480, np.int32), [], np.eye(4)))
    cloud = fuse(views)
    assert cloud.starts == (0, 7, 7, 19)
    for i, view in enumerate(views):
        sl = cloud.of_view(i)
        assert np.array_equal(cloud.points[sl], view.world) and np.array_equal(cloud.u[sl], view.u)
