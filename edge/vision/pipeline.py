"""The measurement pipeline: capture in, dimensions (or a reasoned rejection) out.

Stages are plain functions in their own modules; this module only orders them, times them and turns
their findings into a `Measurement`.  Every measurement's log lines carry its capture id.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import structlog

from edge.errors import EdgeError
from edge.results import Quality, ReasonCode, ResultStatus
from edge.vision.capture import Capture, CaptureFrame
from edge.vision.config import MeasureSettings, RigSection, ScaleSection, VisionSection
from edge.vision.dimensions import BagDimensions, measure_dimensions
from edge.vision.frames import (
    GeometricRoi,
    PixelBox,
    RoiStage,
    ViewPoints,
    deproject,
    drop_flying_pixels,
    validate_frame,
)
from edge.vision.freespace import free_space, viewing_rays
from edge.vision.fuse import FusedCloud, ViewCorrection, fuse, level_view
from edge.vision.measurement import Measurement, log_outcome, with_verdict
from edge.vision.noise import DepthNoise, depth_noise
from edge.vision.plane import BeltPlane, ransac_plane
from edge.vision.pose import Mat4, rig_camera_to_world, transform_points
from edge.vision.segment import Grid, point_spacing_m, segment_bag, segmentation_grid

log = structlog.get_logger(component="vision.pipeline")


class _Timer:
    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t0) * 1000.0


def frame_pose(frame: CaptureFrame, rig: RigSection) -> Mat4:
    """The frame's recorded pose, or the rig model's (with the calibrated angle offset) when absent."""
    if frame.camera_to_world is not None:
        return frame.camera_to_world
    angle = frame.angle_deg + rig.offset_for(frame.angle_deg)
    return rig_camera_to_world(angle, rig.radius_m, rig.axis_height_m)


def rail_axis_height_m(poses: list[Mat4], fallback_m: float) -> float:
    """Height of the rail axis: where the cameras' optical axes meet in the rail's (Y, Z) plane.

    Every rig pose looks at the axis, so with two or more distinct angles the axis follows from the
    poses themselves; with one view (or parallel ones) the configured height stands.
    """
    a_rows, b_rows = [], []
    for m in poses:
        c, d = m[1:3, 3], m[1:3, 2]
        n = np.array([-d[1], d[0]])
        norm = float(np.linalg.norm(n))
        if norm < 1e-6:
            continue
        n /= norm
        a_rows.append(n)
        b_rows.append(float(n @ c))
    if len(a_rows) < 2:
        return fallback_m
    a, b = np.array(a_rows), np.array(b_rows)
    if np.linalg.cond(a) > 1e3:
        return fallback_m
    (_, z), *_ = np.linalg.lstsq(a, b, rcond=None)
    return float(z) if np.isfinite(z) else fallback_m


def _box_at_station(boxes: list[PixelBox], intr: Any, camera_to_world: Mat4) -> PixelBox | None:
    """The detected box that holds the station centre, or the one nearest it."""
    if not boxes:
        return None
    centre = transform_points(np.linalg.inv(camera_to_world), np.array([[0.0, 0.0, 0.05]]))[0]
    if centre[2] <= 0:
        return max(boxes, key=lambda b: b.area)
    u = intr.fx * centre[0] / centre[2] + intr.cx
    v = intr.fy * centre[1] / centre[2] + intr.cy

    def distance(b: PixelBox) -> float:
        du = max(b.x0 - u, 0.0, u - b.x1)
        dv = max(b.y0 - v, 0.0, v - b.y1)
        return float(np.hypot(du, dv))

    return min(boxes, key=distance)


DIMENSION_MAX_POINTS = 60_000  # bag points the dimension stage works on (a regular subsample beyond)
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
    return float(1.4826 * np.median(np.abs(v - np.median(v))))


BAND_CUT_ROWS = 0.15  # of the bag's image rows: fewer touching the left no-data band is a hole, not a cut


def _cut_by_image_edge(view: ViewPoints, bag_sel: np.ndarray, width: int, height: int, margin: int) -> bool:
    """Whether the bag's pixels reach the image border, or run into the left no-data band.

    The band test is per image row: the bag's leftmost pixel in that row sits at the row's first pixel
    with data.  A D4xx's band does that over a stretch of rows; a hole or a stereo shadow that happens
    to reach the image's left edge does it in a few, so it takes `BAND_CUT_ROWS` of the bag's rows."""
    u, v = view.u[bag_sel], view.v[bag_sel]
    if u.size == 0:
        return False
    if bool(
        np.any(u < margin) | np.any(u >= width - margin) | np.any(v < margin) | np.any(v >= height - margin)
    ):
        return True
    first_u = np.full(height, width, np.int64)
    np.minimum.at(first_u, v, u)
    rows = np.nonzero(first_u < width)[0]
    touching = first_u[rows] < view.left_limit[rows] + margin
    return int(touching.sum()) >= max(3, int(np.ceil(BAND_CUT_ROWS * rows.size)))


def measure_capture(capture: Capture, settings: MeasureSettings, roi: RoiStage | None = None) -> Measurement:
    """Measure one capture.  Never raises for bad content: that becomes a `failed`/`rejected` result.

    ``roi`` defaults to the stage the settings select (`vision.roi`)."""
    cid = capture.capture_id
    if roi is None:  # a model that will not load is a configuration error, not a bad capture: it raises
        from edge.vision.roi import make_roi

        roi = make_roi(settings.vision)
    with structlog.contextvars.bound_contextvars(capture_id=cid):
        try:
            m = _measure(capture, settings, roi)
        except EdgeError as exc:
            m = Measurement(cid, ResultStatus.FAILED, reason=ReasonCode.BAD_CAPTURE, message=str(exc))
        log_outcome(m)
        return m


@dataclass
class PreparedView:
    """One view through the per-view stages (validate, ROI, detect, deproject, level).

    `measure_capture` prepares every view and then fuses them; the station prepares each view as
    soon as it is captured, while the rail moves on, and fuses them after the last (`finish`).
    Both run the same code with the same per-view seeds, so they measure alike."""

    angle_deg: float
    view: ViewPoints | None  # None: the ROI stage found nothing in this view
    detections: list[PixelBox] | None  # the detector's boxes (detector ROI only)
    correction: ViewCorrection | None
    timings_ms: dict[str, float]


def _stages(vc: VisionSection, roi_stage: RoiStage | None) -> tuple[RoiStage, RoiStage | None]:
    """(ROI stage for deprojection, detector or None).  A detector finds the bag; the station volume
    is still deprojected, since levelling and free space need the belt around the bag.  A geometric
    stage given in its place simply replaces it."""
    station_roi = GeometricRoi(
        vc.station_half_length_m, vc.station_half_width_m, vc.limits.max_height_mm / 1000
    )
    detector = roi_stage if roi_stage is not None and roi_stage.name == "detector" else None
    roi = roi_stage if roi_stage is not None and detector is None else station_roi
    return roi, detector


def top_view_angle_deg(angles_deg: list[float]) -> float:
    """The view nearest straight down: the one whose detector verdict is cross-checked."""
    return min(angles_deg, key=abs)


def capture_axis_height_m(frames: list[CaptureFrame], rig: RigSection) -> float:
    """The rail axis height for a capture's views (from their poses, see `rail_axis_height_m`)."""
    return rail_axis_height_m([frame_pose(fr, rig) for fr in frames], rig.axis_height_m)


def prepare_view(
    frame: CaptureFrame,
    index: int,
    intr: Any,
    settings: MeasureSettings,
    roi_stage: RoiStage | None,
    axis_height_m: float,
    noise: DepthNoise | None = None,
    detect: bool = True,
) -> PreparedView:
    """The per-view stages for view ``index`` of a capture; raises `EdgeError` for a bad frame.

    ``noise`` is the capture's depth noise (default: the config's camera); ``detect`` runs the
    detector on this view (only the top view's verdict is used, see `top_view_angle_deg`)."""
    vc = settings.vision
    noise = noise or depth_noise(vc.depth_noise_mm_at_1m)
    timer = _Timer()
    roi, detector = _stages(vc, roi_stage)
    pose = frame_pose(frame, settings.rig)
    with timer.stage("validate"):
        validate_frame(frame, intr)
        depth = drop_flying_pixels(frame.depth_m)
    with timer.stage("roi"):
        boxes = roi.boxes(depth, intr, pose)
    if not boxes:
        return PreparedView(frame.angle_deg, None, None, None, timer.ms)
    detections = None
    if detector is not None and detect:
        with timer.stage("detect"):
            detections = detector.boxes(depth, intr, pose)
    with timer.stage("deproject"):
        work = CaptureFrame(frame.angle_deg, depth, pose, name=frame.name)
        view = deproject(
            work, intr, pose, boxes, vc.min_range_m, vc.max_range_m, vc.belt_pixel_step, vc.belt_search_band_m
        )
    correction = None
    if vc.refine_views:
        with timer.stage("refine"):
            rng = np.random.default_rng([vc.seed, index])  # per view: the same result in any order
            near = np.abs(view.world[:, 2]) < vc.belt_search_band_m
            tolerance = belt_tolerance_m(vc.plane_tolerance_m, noise.at_median_range(view.cam[near, 2]))
            correction = level_view(
                view, axis_height_m, vc.belt_search_band_m, tolerance, vc.max_refine_deg, rng
            )
    return PreparedView(frame.angle_deg, view, detections, correction, timer.ms)


def belt_tolerance_m(configured_m: float, sigma_m: float) -> float:
    """The belt's inlier band: the configured one, or 2.5 σ of the depth noise where the belt is seen."""
    return max(configured_m, 2.5 * sigma_m)


def _measure(capture: Capture, settings: MeasureSettings, roi_stage: RoiStage | None) -> Measurement:
    t_all = time.perf_counter()
    axis_h = capture_axis_height_m(capture.frames, settings.rig)
    noise = depth_noise(settings.vision.depth_noise_mm_at_1m, capture.extra)
    top_angle = top_view_angle_deg([fr.angle_deg for fr in capture.frames])
    prepared = [
        prepare_view(fr, i, capture.intrinsics, settings, roi_stage, axis_h, noise, fr.angle_deg == top_angle)
        for i, fr in enumerate(capture.frames)
    ]
    return finish(
        capture.capture_id, capture.intrinsics, prepared, settings, roi_stage, t_all=t_all, noise=noise
    )


def finish_measurement(
    capture_id: str,
    intr: Any,
    prepared: list[PreparedView],
    settings: MeasureSettings,
    roi_stage: RoiStage | None,
) -> Measurement:
    """Fuse views prepared one by one (`prepare_view`) into a `Measurement`; never raises for bad
    content, like `measure_capture`."""
    with structlog.contextvars.bound_contextvars(capture_id=capture_id):
        try:
            m = finish(capture_id, intr, prepared, settings, roi_stage)
        except EdgeError as exc:
            m = Measurement(capture_id, ResultStatus.FAILED, reason=ReasonCode.BAD_CAPTURE, message=str(exc))
        log_outcome(m)
        return m


def finish(
    cid: str,
    intr: Any,
    prepared: list[PreparedView],
    settings: MeasureSettings,
    roi_stage: RoiStage | None,
    t_all: float | None = None,
    noise: DepthNoise | None = None,
) -> Measurement:
    """Everything after the per-view stages: detector gating, fusion, belt plane, segmentation,
    dimensions and limits.  ``total`` is the per-view stages' time plus this function's."""
    vc = settings.vision
    noise = noise or depth_noise(vc.depth_noise_mm_at_1m)
    t_finish = time.perf_counter()
    timer = _Timer()
    for p in prepared:
        for k, v in p.timings_ms.items():
            timer.ms[k] = timer.ms.get(k, 0.0) + v
    prepared_ms = sum(sum(p.timings_ms.values()) for p in prepared)
    _, detector = _stages(vc, roi_stage)
    kept = [p for p in prepared if p.view is not None]
    views: list[ViewPoints] = [p.view for p in kept if p.view is not None]
    detections: list[list[PixelBox]] = [p.detections or [] for p in kept]
    corrections: list[ViewCorrection] = [p.correction for p in kept if p.correction is not None]
    rng = np.random.default_rng(vc.seed)

    def totals() -> dict[str, float]:
        out = dict(timer.ms)
        if t_all is not None:
            out["total"] = (time.perf_counter() - t_all) * 1000.0
        else:
            out["total"] = prepared_ms + (time.perf_counter() - t_finish) * 1000.0
        return out

    if not views:
        return with_verdict(
            Measurement(cid, ResultStatus.REJECTED, reason=ReasonCode.NO_BAG, message="no view shows a bag",
                        timings_ms=totals(), corrections=corrections), None)  # fmt: skip
    top_index = int(np.argmin([abs(v.angle_deg) for v in views]))  # the view nearest straight down
    # The detector's verdict on the top view: a second opinion, never the judge (docs/detector.md).
    verdict: str | None = None
    if detector is not None and kept[top_index].detections is not None:
        top_view = views[top_index]
        station_box = _box_at_station(detections[top_index], intr, top_view.camera_to_world)
        verdict = "no_bag" if station_box is None else station_box.label

    def reject(reason: ReasonCode, message: str, **extra: Any) -> Measurement:
        m = Measurement(
            cid,
            ResultStatus.REJECTED,
            reason=reason,
            message=message,
            timings_ms=totals(),
            corrections=corrections,
            **extra,
        )
        return with_verdict(m, verdict)

    with timer.stage("fuse"):
        cloud: FusedCloud = fuse(views)
    with timer.stage("plane"):
        near = np.abs(cloud.points[:, 2]) < vc.belt_search_band_m
        cam_z = np.concatenate([v.cam[:, 2] for v in views])
        tolerance = belt_tolerance_m(vc.plane_tolerance_m, noise.at_median_range(cam_z[near]))
        if vc.belt_plane == "calibrated" and vc.belt_plane_coeffs is not None:
            plane = BeltPlane.from_coeffs(vc.belt_plane_coeffs)
        else:
            plane = ransac_plane(cloud.points[near], tolerance, rng)
        height = plane.height_m(cloud.points)
        belt_sigma = robust_sigma(height[near & (np.abs(height) < 3.0 * tolerance)])
    # Objects stand clear of the belt's own noise (and of what a floor that is not flat adds to it).
    min_height = max(vc.min_object_height_m, 3.5 * belt_sigma)
    grid = Grid(vc.station_half_length_m, vc.station_half_width_m, vc.grid_mm / 1000.0)
    with timer.stage("segment"):
        above = height > min_height
        seg_grid = segmentation_grid(grid, point_spacing_m(cloud.points[above, :2]))
        seg = segment_bag(
            cloud.points, height, seg_grid, min_height, belt_band_m=max(2.0 * belt_sigma, tolerance)
        )
    if seg.reason == ReasonCode.NO_BAG and seg.others:
        # No bag covers the station centre, but one is cut by the edge of the top view: it is the
        # bag under test, misplaced, rather than an empty station.
        edge_band = 2.0 * seg_grid.cell_m
        top = views[top_index]
        for obj in seg.others:
            xy = cloud.points[obj, :2]
            off_region = bool(
                np.any(np.abs(xy[:, 0]) > grid.half_length_m - edge_band)
                | np.any(np.abs(xy[:, 1]) > grid.half_width_m - edge_band)
            )
            if off_region or _cut_by_image_edge(
                top, obj[cloud.view_index == top_index], intr.width, intr.height, vc.edge_margin_px
            ):
                return reject(
                    ReasonCode.BAG_PARTIAL,
                    f"the bag is off the station centre and cut off at the edge of the "
                    f"{top.angle_deg:g} deg view",
                )
    if seg.reason != ReasonCode.NONE or seg.bag_mask is None:
        return reject(seg.reason, seg.message)
    # The detector's boxes gate the capture (above) but do not trim the bag: a box edge is where the
    # detector found the bag, not a measurement, and a large bag's boxes fall short of its ends.
    bag = seg.bag_mask
    n_bag = int(bag.sum())
    view = views[top_index]
    sel = bag[cloud.view_index == top_index]
    if _cut_by_image_edge(view, sel, intr.width, intr.height, vc.edge_margin_px):
        return reject(
            ReasonCode.BAG_PARTIAL,
            f"the bag is cut off at the edge of the {view.angle_deg:g} deg view",
            bag_points=n_bag,
        )
    need = min_bag_points_for(vc.min_bag_points, intr.width, intr.height)
    if n_bag < need:
        return reject(
            ReasonCode.TOO_FEW_POINTS,
            f"{n_bag} points on the bag (need {need} at {intr.width}×{intr.height})",
            bag_points=n_bag,
        )
    with timer.stage("dimensions"):
        belt_band = max(2.0 * belt_sigma, tolerance)
        free = free_space(views, cloud, height, plane, vc.stereo_baseline_m, belt_band, noise)
        # Dense views put ~100 k points on a bag; the sides' statistics are noise-limited long before
        # that, so a regular subsample measures alike at a fraction of the cost (sparse data: all).
        idx = np.flatnonzero(bag)
        spacing = point_spacing_m(cloud.points[idx, :2])
        idx = idx[:: idx.size // DIMENSION_MAX_POINTS + 1]
        dims = apply_scale(
            measure_dimensions(
                cloud.points[idx],
                height[idx],
                grid,
                vc.shoulder_model,
                free,
                sigma_pt=noise.sigma_m(cloud.range_m[idx]),
                rays=viewing_rays(cloud, views, idx),
                spacing_m=spacing,
                shape=vc.bag_shape,
            ),
            vc.scale,
        )
    lim = vc.limits
    for name, val, lo, hi in (
        ("length", dims.length_mm, lim.min_length_mm, lim.max_length_mm),
        ("width", dims.width_mm, lim.min_width_mm, lim.max_width_mm),
        ("height", dims.height_mm, lim.min_height_mm, lim.max_height_mm),
    ):
        if not lo <= val <= hi:
            return reject(
                ReasonCode.SIZE_OUT_OF_LIMITS,
                f"{name} {val:.1f} mm is outside the configured {lo:g}..{hi:g} mm",
                dims=dims,
                bag_points=n_bag,
            )
    if dims.quality is not None:
        for name, q in dims.quality:
            if q.uncertainty_mm > vc.max_uncertainty_mm:
                return reject(
                    ReasonCode.LOW_CONFIDENCE,
                    f"{name} is known only to ±{q.uncertainty_mm:.1f} mm (1 sigma, from {q.evidence.slug}); "
                    f"the configured limit is {vc.max_uncertainty_mm:g} mm",
                    dims=dims,
                    bag_points=n_bag,
                )
    m = with_verdict(
        Measurement(
            cid, ResultStatus.OK, dims=dims, timings_ms=totals(), corrections=corrections, bag_points=n_bag
        ),
        verdict,
    )
    m.debug = {"cloud": cloud, "bag": bag, "height": height, "views": views, "grid": grid, "plane": plane}
    return m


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
