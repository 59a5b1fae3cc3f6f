"""Each pipeline stage on synthetic input, with its bad-input cases."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from edge.errors import CaptureError, PipelineError
from edge.results import ReasonCode
from edge.vision.capture import CaptureFrame, Intrinsics
from edge.vision.dimensions import measure_dimensions
from edge.vision.frames import (
    GeometricRoi,
    PixelBox,
    deproject,
    drop_flying_pixels,
    left_data_limit,
    validate_frame,
)
from edge.vision.fuse import level_view
from edge.vision.plane import BeltPlane, ransac_plane
from edge.vision.pose import rig_camera_to_world, rotation_about_axis, transform_points
from edge.vision.render import colorize_depth
from edge.vision.segment import (
    Grid,
    _flat_max_height,
    cell_max_height,
    height_map,
    join_fragments,
    point_spacing_m,
    segment_bag,
    segmentation_grid,
)

INTR = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)


def frame(depth: np.ndarray, angle: float = 0.0) -> CaptureFrame:
    return CaptureFrame(angle, depth.astype(np.float32), name=f"view {angle:g}")


# --- validate ---------------------------------------------------------------------------------


def test_validate_accepts_a_normal_frame() -> None:
    validate_frame(frame(np.full((48, 64), 0.5)), INTR)


@pytest.mark.parametrize(
    ("depth", "message"),
    [
        (np.full((48, 63), 0.5), "depth is 63×48, intrinsics say 64×48"),
        (np.where(np.eye(48, 64) > 0, np.nan, 0.5), "NaN or infinity"),
        (np.where(np.eye(48, 64) > 0, np.inf, 0.5), "NaN or infinity"),
        (np.where(np.eye(48, 64) > 0, -np.inf, 0.5), "NaN or infinity"),
        (np.where(np.eye(48, 64) > 0, np.nan, -0.1), "NaN or infinity"),  # NaN named before the sign
        (np.full((48, 64), -0.1), "negative values"),
        (np.zeros((48, 64)), "only 0.0 % of pixels have depth"),
    ],
)
def test_validate_names_the_frame_and_the_defect(depth: np.ndarray, message: str) -> None:
    with pytest.raises(CaptureError, match="view 0") as info:
        validate_frame(frame(depth), INTR)
    assert message in str(info.value)


# --- render, flying pixels, left band --------------------------------------------------------------


def test_colorize_marks_no_data_black_and_near_red() -> None:
    d = np.array([[0.0, 0.2, 1.6]], np.float32)
    rgb = colorize_depth(d)
    assert rgb.shape == (1, 3, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [0, 0, 0]
    assert rgb[0, 1, 0] > rgb[0, 1, 2]  # near: red dominates
    assert rgb[0, 2, 2] > rgb[0, 2, 0]  # far: blue dominates
    with pytest.raises(ValueError, match="2-D"):
        colorize_depth(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="must exceed"):
        colorize_depth(d, 1.0, 0.5)


def test_flying_pixel_between_foreground_and_background_is_dropped() -> None:
    d = np.full((9, 9), 1.0, np.float32)
    d[:, :4] = 0.5
    d[4, 4] = 0.75  # a mixed pixel on the edge
    out = drop_flying_pixels(d)
    assert out[4, 4] == 0.0
    assert out[4, 3] == 0.5 and out[4, 5] == 1.0  # true edge pixels stay


def test_flying_pixels_in_a_sparse_image_are_judged_by_their_valid_neighbours() -> None:
    # A voxel-thinned cloud re-gridded into an image has a hole in every other pixel: empty neighbours
    # must not vote, or every pixel next to a hole would be dropped as "far from the median".
    d = np.zeros((20, 20), np.float32)
    d[::2, ::2] = 1.0
    d[1::2, 1::2] = 1.0
    out = drop_flying_pixels(d)
    assert np.array_equal(out, d)  # a sieve of one surface keeps every pixel
    d[9, 9] = 1.3  # a streak pixel among sparse valid neighbours
    out = drop_flying_pixels(d)
    assert out[9, 9] == 0.0 and np.count_nonzero(out) == np.count_nonzero(d) - 1
    lonely = np.zeros((5, 5), np.float32)
    lonely[2, 2], lonely[0, 0] = 2.0, 1.0  # too few neighbours to be outvoted: kept
    assert np.array_equal(drop_flying_pixels(lonely), lonely)


def test_left_data_limit_finds_the_invalid_band() -> None:
    d = np.full((3, 10), 0.5, np.float32)
    d[:, :4] = 0.0
    d[2, :] = 0.0
    assert left_data_limit(d).tolist() == [4, 4, 10]


# --- deproject and ROI -----------------------------------------------------------------------


def test_deproject_principal_point_lands_on_the_optical_axis() -> None:
    d = np.zeros((48, 64), np.float32)
    d[23, 31] = 0.5  # near the principal point (31.5, 23.5)
    d[0, 0] = 5.0  # beyond the pass-through range
    pose = rig_camera_to_world(0.0, 0.6, 0.0)
    vp = deproject(frame(d), INTR, pose, [PixelBox(0, 0, 64, 48)], 0.15, 2.5)
    assert vp.cam.shape == (1, 3)
    np.testing.assert_allclose(vp.cam[0], [-0.5 * 0.5 / 40, -0.5 * 0.5 / 40, 0.5], atol=1e-9)
    # The top camera sits 0.6 m above the belt: a point 0.5 m in front of it is 0.1 m up.
    assert vp.world[0, 2] == pytest.approx(0.1, abs=1e-3)


def test_deproject_keeps_only_roi_pixels() -> None:
    d = np.full((48, 64), 0.5, np.float32)
    vp = deproject(frame(d), INTR, np.eye(4), [PixelBox(10, 5, 20, 15)], 0.15, 2.5)
    assert vp.u.min() == 10 and vp.u.max() == 19 and vp.v.min() == 5 and vp.v.max() == 14
    assert deproject(frame(d), INTR, np.eye(4), [], 0.15, 2.5).cam.shape == (0, 3)


def test_belt_thinning_keeps_every_bag_point_and_every_nth_belt_pixel_bit_for_bit() -> None:
    # A belt at z = 0 (0.6 m below the camera) with a box on it: the thinned view is exactly the
    # full view's bag points plus its belt points on the every-3rd-pixel grid, values unchanged.
    d = np.full((48, 64), 0.6, np.float32)
    d[15:30, 20:40] = 0.45
    pose = rig_camera_to_world(0.0, 0.6, 0.0)
    box = [PixelBox(0, 0, 64, 48)]
    full = deproject(frame(d), INTR, pose, box, 0.15, 2.5, belt_step=1, belt_band_m=0.025)
    thin = deproject(frame(d), INTR, pose, box, 0.15, 2.5, belt_step=3, belt_band_m=0.025)
    keep = (np.abs(full.world[:, 2]) > 0.025) | ((full.u % 3 == 0) & (full.v % 3 == 0))
    assert 0 < keep.sum() < len(keep)
    for name in ("cam", "world", "u", "v"):
        assert np.array_equal(getattr(thin, name), getattr(full, name)[keep]), name
    np.testing.assert_array_equal(full.world, transform_points(pose, full.cam))


@pytest.mark.parametrize("angle", [-60.0, 0.0, 35.0])
def test_belt_thinning_decides_pixels_at_the_band_s_edge_as_the_full_view_does(angle: float) -> None:
    # Heights straddling the band's edge by micrometres: the float32 pass must hand them to the float64
    # check, so the thinned view keeps exactly the full view's off-belt pixels.
    intr = Intrinsics(640, 480, 384.0, 384.0, 319.5, 239.5)
    pose = rig_camera_to_world(angle, 0.6, 0.05)
    full_d = np.full((480, 640), 0.6, np.float32)
    full_view = deproject(frame(full_d, angle), intr, pose, [PixelBox(0, 0, 640, 480)], 0.15, 2.5)
    # Depth along each pixel's ray that puts it at a height of 25 mm ± a few micrometres.
    ray_z = full_view.world[:, 2] - pose[2, 3]
    rng = np.random.default_rng(3)
    target = 0.025 + rng.normal(0.0, 5e-6, ray_z.size) * rng.choice([1.0, 100.0], ray_z.size)
    depth = np.zeros((480, 640), np.float32)
    depth[full_view.v, full_view.u] = 0.6 * (target - pose[2, 3]) / ray_z
    box = [PixelBox(0, 0, 640, 480)]
    full = deproject(frame(depth, angle), intr, pose, box, 0.15, 2.5, belt_step=1, belt_band_m=0.025)
    thin = deproject(frame(depth, angle), intr, pose, box, 0.15, 2.5, belt_step=2, belt_band_m=0.025)
    off = np.abs(full.world[:, 2]) > 0.025
    assert 1000 < off.sum() < off.size - 1000  # both sides of the edge are well populated
    keep = off | ((full.u % 2 == 0) & (full.v % 2 == 0))
    for name in ("cam", "world", "u", "v"):
        assert np.array_equal(getattr(thin, name), getattr(full, name)[keep]), name


def _median_of_valid_neighbours_reference(d: np.ndarray, step_m: float) -> np.ndarray:
    """`drop_flying_pixels` the slow way: per pixel, the median of its valid 3×3 neighbourhood."""
    out = d.copy()
    h, w = d.shape
    for r in range(h):
        for c in range(w):
            if d[r, c] <= 0:
                continue
            nb = d[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2]
            nb = np.sort(nb[nb > 0])
            if nb.size < 3:
                continue
            n = nb.size
            med = nb[(n - 1) // 2] if n % 2 else np.float32(0.5) * (nb[n // 2 - 1] + nb[n // 2])
            if abs(d[r, c] - med) > step_m:
                out[r, c] = 0.0
    return out


def test_flying_pixels_are_the_median_rule_exactly_on_holes_edges_and_sieves() -> None:
    rng = np.random.default_rng(8)
    d = np.full((40, 50), 0.9, np.float32) + rng.normal(0, 0.004, (40, 50)).astype(np.float32)
    d[10:30, 15:35] = 0.6 + rng.normal(0, 0.004, (20, 20)).astype(np.float32)  # a box: real edges
    d[12:14, 20:24] = 0.0  # a hole on it
    d[rng.random(d.shape) < 0.3] = 0.0  # a sieve: most pixels have empty neighbours
    d[5, 5:9] = (0.75, 0.9, 0.66, 0.72)  # streak pixels
    for step in (0.02, 0.005):
        assert np.array_equal(drop_flying_pixels(d, step), _median_of_valid_neighbours_reference(d, step))


def test_geometric_roi_covers_the_station_and_clips_to_the_image() -> None:
    roi = GeometricRoi(0.2, 0.15, 0.2)
    box = roi.boxes(np.zeros((48, 64), np.float32), INTR, rig_camera_to_world(0.0, 0.6, 0.0))[0]
    assert 0 <= box.x0 < 32 < box.x1 <= 64 and 0 <= box.y0 < 24 < box.y1 <= 48
    wide = GeometricRoi(3.0, 3.0, 0.2).boxes(
        np.zeros((48, 64), np.float32), INTR, rig_camera_to_world(0.0, 0.6, 0)
    )
    assert wide[0].area == 64 * 48


# --- plane and levelling -----------------------------------------------------------------------


def belt(n: int, rng: np.random.Generator, tilt_deg: float = 0.0, noise: float = 0.001) -> np.ndarray:
    xy = rng.uniform(-0.4, 0.4, (n, 2))
    z = xy[:, 1] * math.tan(math.radians(tilt_deg)) + rng.normal(0, noise, n)
    return np.column_stack([xy, z])


def test_ransac_finds_the_belt_among_outliers() -> None:
    rng = np.random.default_rng(3)
    pts = np.vstack([belt(5000, rng, tilt_deg=1.0), rng.uniform(-0.4, 0.4, (2000, 3))])
    plane = ransac_plane(pts, 0.004, rng)
    assert plane.tilt_about_x_deg == pytest.approx(-1.0, abs=0.05)
    assert plane.inliers > 4000
    assert plane.rms_m < 0.002


def test_ransac_among_rows_is_the_plane_of_those_rows() -> None:
    # The fused belt's plane is fitted among the near rows of the whole cloud, without gathering them.
    rng = np.random.default_rng(4)
    pts = np.vstack([belt(9000, rng, tilt_deg=0.5), rng.uniform(-0.4, 0.4, (3000, 3))]).astype(np.float32)
    for n_near in (40_000, 9000, 4000):  # more, and fewer, candidates than the sample and the polish
        big = np.vstack([pts] * 5)[: max(n_near, 12_000)]
        among = np.flatnonzero(np.abs(big[:, 2]) < 0.05)[:n_near]
        gathered = ransac_plane(big[among], 0.004, np.random.default_rng(1))
        assert ransac_plane(big, 0.004, np.random.default_rng(1), among=among) == gathered
    with pytest.raises(PipelineError, match="only 10 candidate points"):
        ransac_plane(pts, 0.004, rng, among=np.arange(10))


def test_ransac_refuses_too_few_points_and_vertical_planes() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(PipelineError, match="only 10 candidate points"):
        ransac_plane(rng.uniform(size=(10, 3)), 0.004, rng)
    wall = np.column_stack([np.zeros(500), rng.uniform(size=500), rng.uniform(size=500)])
    with pytest.raises(PipelineError, match="no near-horizontal plane"):
        ransac_plane(wall, 0.004, rng)


def test_calibrated_plane_from_coeffs_normalises_and_points_up() -> None:
    p = BeltPlane.from_coeffs([0.0, 0.0, -2.0, 0.02])
    assert p.normal == (0.0, 0.0, 1.0) and p.d == pytest.approx(-0.01)
    with pytest.raises(PipelineError, match="has no normal"):
        BeltPlane.from_coeffs([0.0, 0.0, 0.0, 1.0])


def test_level_view_recovers_a_rail_angle_error() -> None:
    from edge.vision.frames import ViewPoints

    rng = np.random.default_rng(5)
    true_belt = belt(8000, rng)
    # A camera whose rail angle is off by +1.2° sees the world rotated; the recorded pose does not know.
    seen = transform_points(rotation_about_axis(1.2, 0.08), true_belt)
    vp = ViewPoints(
        60.0,
        seen,
        seen.copy(),
        np.zeros(len(seen), np.int32),
        np.zeros(len(seen), np.int32),
        np.zeros(48, np.int32),
        [],
        rig_camera_to_world(60.0, 0.6, 0.08),
    )
    corr = level_view(vp, 0.08, 0.05, 0.004, 4.0, rng)
    assert corr.roll_deg == pytest.approx(-1.2, abs=0.03)
    assert abs(float(np.median(vp.world[:, 2]))) < 0.0005
    far = transform_points(rotation_about_axis(8.0, 0.08), true_belt)
    vp2 = ViewPoints(60.0, far, far.copy(), vp.u, vp.v, vp.left_limit, [], vp.camera_to_world)
    with pytest.raises(PipelineError, match=r"rolled .* about the rail axis"):
        level_view(vp2, 0.08, 0.2, 0.004, 4.0, rng)


# --- segmentation -----------------------------------------------------------------------------------


def box_points(cx: float, cy: float, lx: float, ly: float, h: float, step: float = 0.003) -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(cx - lx / 2, cx + lx / 2, step), np.arange(cy - ly / 2, cy + ly / 2, step))
    return np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, h)])


GRID = Grid(0.6, 0.5, 0.002)


def test_segment_picks_the_bag_at_the_centre_and_ignores_a_guard() -> None:
    bag = box_points(0.02, 0.0, 0.24, 0.16, 0.1)
    neighbour = box_points(0.4, 0.0, 0.2, 0.16, 0.1)
    guard = box_points(0.0, 0.45, 1.3, 0.02, 0.08)
    pts = np.vstack([bag, neighbour, guard])
    seg = segment_bag(pts, pts[:, 2], GRID, 0.012)
    assert seg.reason == ReasonCode.NONE and seg.bag_mask is not None
    assert seg.bag_mask[: len(bag)].all() and not seg.bag_mask[len(bag) :].any()
    assert seg.objects == 2


def belt_points(exclude: list[tuple[float, float, float, float]], step: float = 0.004) -> np.ndarray:
    """Belt (z = 0) over the station, except inside the given (x0, x1, y0, y1) rectangles."""
    pts = box_points(0.0, 0.0, 1.2, 1.0, 0.0, step)
    keep = np.ones(len(pts), bool)
    for x0, x1, y0, y1 in exclude:
        keep &= ~((pts[:, 0] > x0) & (pts[:, 0] < x1) & (pts[:, 1] > y0) & (pts[:, 1] < y1))
    return pts[keep]


def test_segment_reasons() -> None:
    empty = np.column_stack([np.random.default_rng(0).uniform(-0.5, 0.5, (1000, 2)), np.zeros(1000)])
    assert segment_bag(empty, empty[:, 2], GRID, 0.012).reason == ReasonCode.NO_BAG
    # Two boxes 2 cm apart with the belt seen between them: two objects.
    two = np.vstack(
        [
            box_points(-0.06, 0.0, 0.1, 0.1, 0.1),
            box_points(0.06, 0.0, 0.1, 0.1, 0.1),
            belt_points([(-0.11, -0.01, -0.05, 0.05), (0.01, 0.11, -0.05, 0.05)]),
        ]
    )
    seg = segment_bag(two, two[:, 2], GRID, 0.012)
    assert seg.reason == ReasonCode.MULTIPLE_OBJECTS and "2 separate objects" in seg.message
    edge = box_points(0.5, 0.0, 0.3, 0.1, 0.1)
    wide = np.vstack([box_points(0.0, 0.0, 0.2, 0.1, 0.1), edge])
    assert segment_bag(wide, wide[:, 2], GRID, 0.012).reason == ReasonCode.NONE
    spill = box_points(0.3, 0.0, 0.7, 0.2, 0.1)
    assert segment_bag(spill, spill[:, 2], GRID, 0.012).reason == ReasonCode.BAG_PARTIAL


def test_fragments_split_by_a_hole_are_one_object_and_neighbours_are_not() -> None:
    # Dark print left a 2 cm strip across a box's top with no depth, and the belt under it is hidden
    # by the box: the two halves are one object.  The same gap with the belt seen in it, or between a
    # box and a lower guard-like block, keeps them apart.
    halves = [box_points(-0.06, 0.0, 0.1, 0.1, 0.1), box_points(0.06, 0.0, 0.1, 0.1, 0.1)]
    hidden_gap = np.vstack([*halves, belt_points([(-0.12, 0.12, -0.06, 0.06)])])
    seg = segment_bag(hidden_gap, hidden_gap[:, 2], GRID, 0.012)
    assert seg.reason == ReasonCode.NONE and seg.objects == 1 and seg.bag_mask is not None
    assert seg.bag_mask[: len(halves[0]) + len(halves[1])].all()
    lower = [halves[0], box_points(0.06, 0.0, 0.1, 0.1, 0.06)]
    steps = np.vstack([*lower, belt_points([(-0.12, 0.12, -0.06, 0.06)])])
    assert segment_bag(steps, steps[:, 2], GRID, 0.012).reason == ReasonCode.MULTIPLE_OBJECTS


def test_fragments_with_no_height_beside_the_gap_stay_apart_without_a_warning() -> None:
    # Two fragments one unseen cell apart; one of them has no finite height where they meet (every
    # cell NaN): there is no evidence they are one object, and no NaN-slice warning either.
    labels = np.zeros((10, 40), np.int32)
    labels[2:8, 1:5] = 1
    labels[2:8, 6:10] = 2
    height = np.full(labels.shape, np.nan)
    height[labels == 1] = 0.1
    belt_seen = np.zeros(labels.shape, bool)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = join_fragments(labels, 3, belt_seen, height, max_gap_cells=2, min_cells=4)
    assert set(np.unique(out)) == {0, 1, 2}
    height[labels == 2] = 0.1
    joined = join_fragments(labels, 3, belt_seen, height, max_gap_cells=2, min_cells=4)
    assert set(np.unique(joined)) == {0, 1}


def test_sparse_points_segment_on_a_coarser_grid() -> None:
    # A voxel-thinned real cloud: a point every 9 mm.  On the 2 mm grid every cell between two points is
    # empty and the box falls apart; the segmentation grid follows the points' spacing.
    box = box_points(0.0, 0.0, 0.28, 0.24, 0.1, step=0.009)
    floor = belt_points([(-0.15, 0.15, -0.13, 0.13)], step=0.009)
    pts = np.vstack([box, floor])
    assert point_spacing_m(box[:, :2]) == pytest.approx(0.009, rel=0.15)
    # Among the rows of a larger cloud, of its full rows: the spacing of those rows alone.
    above = np.flatnonzero(pts[:, 2] > 0.012)
    assert point_spacing_m(pts, among=above) == point_spacing_m(pts[above][:, :2])
    dense = box_points(0.0, 0.0, 0.5, 0.4, 0.1, step=0.002)  # over 20 000 points: measured on a subsample
    idx = np.arange(0, dense.shape[0], 2)
    assert point_spacing_m(dense, among=idx) == point_spacing_m(dense[idx][:, :2])
    grid = segmentation_grid(GRID, point_spacing_m(box[:, :2]))
    assert grid.cell_m == pytest.approx(1.5 * point_spacing_m(box[:, :2]))
    seg = segment_bag(pts, pts[:, 2], grid, 0.012)
    assert seg.reason == ReasonCode.NONE and seg.bag_mask is not None and seg.bag_mask[: len(box)].all()
    assert segmentation_grid(GRID, 0.001) is GRID  # dense data keep the measurement grid


def test_height_map_takes_the_median_per_cell() -> None:
    xy = np.array([[0.0005, 0.0005]] * 3 + [[0.01, 0.01]])
    h = np.array([0.1, 0.3, 0.2, 0.05])
    hm, counts = height_map(xy, h, Grid(0.02, 0.02, 0.002))
    assert np.nanmax(hm) == pytest.approx(0.2) and counts.max() == 3 and int(np.isfinite(hm).sum()) == 2


# --- dimensions --------------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, -55.0, 90.0])
def test_dimensions_of_a_box_are_yaw_invariant(yaw_deg: float) -> None:
    rng = np.random.default_rng(1)
    top = box_points(0.0, 0.0, 0.3, 0.2, 0.0, 0.002)
    top[:, 2] = 0.12 + rng.normal(0, 0.0005, len(top))
    zs = np.linspace(0.0, 0.12, 60)
    sides = []
    for z in zs:
        for x in np.arange(-0.15, 0.15, 0.002):
            sides += [[x, -0.1, z], [x, 0.1, z]]
        for y in np.arange(-0.1, 0.1, 0.002):
            sides += [[-0.15, y, z], [0.15, y, z]]
    pts = np.vstack([top, np.array(sides)])
    t = math.radians(yaw_deg)
    rot = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
    pts = pts @ rot.T + [0.03, -0.02, 0.0]
    d = measure_dimensions(pts, pts[:, 2], GRID, use_shoulder_model=True)
    assert d.length_mm == pytest.approx(300, abs=2.5)
    assert d.width_mm == pytest.approx(200, abs=2.5)
    assert d.height_mm == pytest.approx(120, abs=1.0)
    assert d.length_mm >= d.width_mm
    assert abs(((d.yaw_deg - yaw_deg) + 90) % 180 - 90) < 1.0
    assert d.volume_l == pytest.approx(0.3 * 0.2 * 0.12 * 1000, rel=0.05)
    assert d.extensions_mm == (0.0, 0.0, 0.0, 0.0)  # every side was seen to the belt


def test_cell_max_height_is_the_highest_point_per_cell_and_nan_where_empty() -> None:
    grid = Grid(0.01, 0.01, 0.01)  # 2 × 2 cells
    xy = np.array([[-0.005, -0.005], [-0.004, -0.006], [0.005, -0.005], [0.02, 0.0]])
    h = np.array([0.03, 0.05, 0.01, 0.9])  # the last point is outside the grid
    out = cell_max_height(xy, h, grid)
    assert out[0, 0] == 0.05 and out[0, 1] == 0.01
    assert np.isnan(out[1, 0]) and np.isnan(out[1, 1])
    # From the points' flat cell indices, as segmentation passes them: the same map.
    row, col, inside = grid.cells(xy)
    flat = row[inside] * grid.shape[1] + col[inside]
    assert np.array_equal(_flat_max_height(flat, h[inside], grid), out, equal_nan=True)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_plane_s_heights_are_the_plain_expression_s_in_the_points_precision(dtype: type) -> None:
    rng = np.random.default_rng(4)
    pts = rng.uniform(-0.6, 0.6, (30_000, 3)).astype(dtype)
    plane = BeltPlane.from_coeffs([0.013, -0.021, 0.9997, 0.0042])
    a, b, c = plane.normal
    want = pts[:, 0] * a + pts[:, 1] * b + pts[:, 2] * c + plane.d
    before = pts.copy()
    got = plane.height_m(pts)
    assert got.dtype == want.dtype == dtype and np.array_equal(got, want)
    assert np.array_equal(pts, before)  # the points are only read


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_cells_are_the_plain_expression_s_for_every_point_in_or_out(dtype: type) -> None:
    # In-place arithmetic and a one-test bounds check: the same cells, and the same "inside", as
    # floor((x + half) / cell) - origin on each axis, whatever the precision, window or point.
    rng = np.random.default_rng(8)
    xy = np.column_stack([rng.uniform(-0.5, 0.5, 50_000), rng.uniform(-0.4, 0.4, 50_000)]).astype(dtype)
    xy[:10] = [[-0.3, -0.2], [0.3 - 1e-9, 0.2 - 1e-9], [0.3, 0.2], [-0.3 - 1e-7, 0.0]] + [[0.0, 0.0]] * 6
    station = Grid(0.3, 0.2, 0.0023)
    for grid in (station, station.window(xy[(np.abs(xy[:, 0]) < 0.1) & (np.abs(xy[:, 1]) < 0.1)], 8)):
        row, col, inside = grid.cells(xy)
        want_col = np.floor((xy[:, 0] + grid.half_length_m) / grid.cell_m).astype(np.int64) - grid.origin[1]
        want_row = np.floor((xy[:, 1] + grid.half_width_m) / grid.cell_m).astype(np.int64) - grid.origin[0]
        rows, cols = grid.shape
        want_inside = (want_col >= 0) & (want_col < cols) & (want_row >= 0) & (want_row < rows)
        assert np.array_equal(col, want_col) and np.array_equal(row, want_row)
        assert np.array_equal(inside, want_inside) and 0 < int(inside.sum()) < xy.shape[0]
        assert row.dtype == col.dtype == np.int64


def test_segment_finds_the_object_at_the_centre_beside_one_off_it() -> None:
    grid = Grid(0.3, 0.2, 0.005)
    rng = np.random.default_rng(3)
    bag = np.column_stack([rng.uniform(-0.05, 0.05, 4000), rng.uniform(-0.04, 0.04, 4000)])
    other = np.column_stack([rng.uniform(0.15, 0.25, 4000), rng.uniform(-0.04, 0.04, 4000)])
    belt = np.column_stack([rng.uniform(-0.3, 0.3, 20000), rng.uniform(-0.2, 0.2, 20000)])
    xy = np.concatenate([bag, other, belt])
    h = np.concatenate([np.full(4000, 0.1), np.full(4000, 0.08), np.zeros(20000)])
    seg = segment_bag(np.column_stack([xy, h]), h, grid, 0.012)
    assert seg.reason == ReasonCode.NONE and seg.objects == 2
    assert seg.bag_mask is not None and seg.bag_mask[:4000].all() and not seg.bag_mask[4000:].any()


def test_a_grid_window_puts_every_point_in_the_same_cell_as_the_station_grid() -> None:
    grid = Grid(0.3, 0.2, 0.002)
    rng = np.random.default_rng(5)
    xy = np.column_stack([rng.uniform(-0.05, 0.08, 3000), rng.uniform(-0.03, 0.06, 3000)])
    h = rng.uniform(0.05, 0.1, 3000)
    win = grid.window(xy, 8)
    assert win.shape[0] < grid.shape[0] and win.shape[1] < grid.shape[1]
    full, full_n = height_map(xy, h, grid)
    part, part_n = height_map(xy, h, win)
    r0, c0 = win.origin
    rows, cols = win.shape
    np.testing.assert_array_equal(part, full[r0 : r0 + rows, c0 : c0 + cols])
    np.testing.assert_array_equal(part_n, full_n[r0 : r0 + rows, c0 : c0 + cols])
    assert int(part_n.sum()) == 3000  # every point is inside the window
    rr, cc = np.nonzero(np.isfinite(part))
    np.testing.assert_array_equal(win.centres(rr, cc), grid.centres(rr + r0, cc + c0))
    # The margin: eight empty cells on every side that is not the station's edge.
    assert np.isnan(part[:8]).all() and np.isnan(part[-8:]).all()
    assert np.isnan(part[:, :8]).all() and np.isnan(part[:, -8:]).all()


def test_footprint_rectangle_from_the_hull_candidates_is_the_one_from_every_cell() -> None:
    # The rectangle is fitted to each row's and column's outermost filled cells only
    # (_hull_candidates): the same rectangle, to the bit, as from every filled cell, however sparse.
    from edge.vision.dimensions import _axis_frame, _footprint, _hull_candidates

    rng = np.random.default_rng(5)
    grid = Grid(0.4, 0.3, 0.002)
    rows_n, cols_n = grid.shape
    rr, cc = np.mgrid[0:rows_n, 0:cols_n]
    for k in range(24):
        angle = rng.uniform(0, np.pi)
        du, dv = (
            (cc - 200) * np.cos(angle) + (rr - 150) * np.sin(angle),
            -(cc - 200) * np.sin(angle) + (rr - 150) * np.cos(angle),
        )
        shape = (np.abs(du) < rng.uniform(40, 120)) & (np.abs(dv) < rng.uniform(30, 90))
        if k % 2:  # a soft bag's rounded outline, with holes where the print gave no depth
            shape = (du / 110) ** 2 + (dv / 70) ** 2 < 1.0
        shape &= rng.random(shape.shape) > rng.uniform(0.0, 0.6)  # holes, up to a voxel-thinned cloud's
        hmap = np.where(shape, 0.1, np.nan)
        r_all, c_all = np.nonzero(shape)
        centre, theta = _axis_frame(grid.centres(r_all, c_all))
        fp = _footprint(np.zeros((1, 3)), grid, hmap)
        assert np.array_equal(fp.centre, centre) and fp.theta == theta
        candidates = _hull_candidates(shape)
        assert not (candidates & ~shape).any() and candidates.sum() <= 2 * (rows_n + cols_n)
