"""The measurement pipeline: capture in, dimensions (or a reasoned rejection) out.

Stages are plain functions in their own modules; this module only orders them, times them and turns
their findings into a `Measurement`.  Every measurement's log lines carry its capture id.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import structlog

from edge.config import RigSection, StationConfig
from edge.errors import EdgeError
from edge.results import ReasonCode
from edge.vision.capture import Capture, CaptureFrame
from edge.vision.config import ScaleSection
from edge.vision.dimensions import BagDimensions, FreeSpace, measure_dimensions
from edge.vision.frames import (
    GeometricRoi,
    PixelBox,
    RoiStage,
    ViewPoints,
    deproject,
    drop_flying_pixels,
    validate_frame,
)
from edge.vision.fuse import FusedCloud, ViewCorrection, fuse, level_view
from edge.vision.plane import BeltPlane, ransac_plane
from edge.vision.pose import Mat4, rig_camera_to_world, transform_points
from edge.vision.segment import Grid, segment_bag

log = structlog.get_logger(component="vision.pipeline")

Status = Literal["ok", "rejected", "error"]


@dataclass
class Measurement:
    """One capture's outcome, as `edge measure --json` prints it."""

    capture: str
    status: Status
    dims: BagDimensions | None = None
    reason: ReasonCode = ReasonCode.NONE
    message: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    corrections: list[ViewCorrection] = field(default_factory=list)
    bag_points: int = 0
    debug: dict[str, Any] = field(default_factory=dict, repr=False)

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"capture": self.capture, "status": self.status}
        if self.status == "ok" and self.dims is not None:
            d = self.dims
            out.update(
                length_mm=round(d.length_mm, 2),
                width_mm=round(d.width_mm, 2),
                height_mm=round(d.height_mm, 2),
                volume_l=round(d.volume_l, 3),
                yaw_deg=round(d.yaw_deg, 2),
            )
        else:
            out["reason"] = {"code": self.reason.slug, "message": self.message}
        out["timings_ms"] = {k: round(v, 2) for k, v in self.timings_ms.items()}
        if self.corrections:
            out["view_roll_deg"] = {f"{c.angle_deg:g}": round(c.roll_deg, 3) for c in self.corrections}
        return out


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


def _cut_by_image_edge(view: ViewPoints, bag_sel: np.ndarray, width: int, height: int, margin: int) -> bool:
    u, v = view.u[bag_sel], view.v[bag_sel]
    if u.size == 0:
        return False
    left = view.left_limit[v] + margin
    return bool(
        np.any(u < np.maximum(left, margin))
        | np.any(u >= width - margin)
        | np.any(v < margin)
        | np.any(v >= height - margin)
    )


def measure_capture(capture: Capture, cfg: StationConfig, roi: RoiStage | None = None) -> Measurement:
    """Measure one capture.  Never raises for bad content: that becomes an `error`/`rejected` result.

    ``roi`` defaults to the stage the config selects (`vision.roi`)."""
    cid = capture.capture_id
    if roi is None:  # a model that will not load is a configuration error, not a bad capture: it raises
        from edge.vision.roi import make_roi

        roi = make_roi(cfg)
    with structlog.contextvars.bound_contextvars(capture_id=cid):
        try:
            m = _measure(capture, cfg, roi)
        except EdgeError as exc:
            m = Measurement(cid, "error", reason=ReasonCode.BAD_CAPTURE, message=str(exc))
        _log_outcome(m)
        return m


def _log_outcome(m: Measurement) -> None:
    if m.status == "ok" and m.dims is not None:
        log.info(
            "measured",
            length_mm=round(m.dims.length_mm, 1),
            width_mm=round(m.dims.width_mm, 1),
            height_mm=round(m.dims.height_mm, 1),
            total_ms=round(m.timings_ms.get("total", 0.0), 1),
        )
    else:
        log.info("not measured", status=m.status, reason=m.reason.slug, message=m.message)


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


def _stages(cfg: StationConfig, roi_stage: RoiStage | None) -> tuple[RoiStage, RoiStage | None]:
    """(ROI stage for deprojection, detector or None).  A detector finds the bag; the station volume
    is still deprojected, since levelling and free space need the belt around the bag.  A geometric
    stage given in its place simply replaces it."""
    vc = cfg.vision
    station_roi = GeometricRoi(
        vc.station_half_length_m, vc.station_half_width_m, vc.limits.max_height_mm / 1000
    )
    detector = roi_stage if roi_stage is not None and roi_stage.name == "detector" else None
    roi = roi_stage if roi_stage is not None and detector is None else station_roi
    return roi, detector


def capture_axis_height_m(frames: list[CaptureFrame], rig: RigSection) -> float:
    """The rail axis height for a capture's views (from their poses, see `rail_axis_height_m`)."""
    return rail_axis_height_m([frame_pose(fr, rig) for fr in frames], rig.axis_height_m)


def prepare_view(
    frame: CaptureFrame,
    index: int,
    intr: Any,
    cfg: StationConfig,
    roi_stage: RoiStage | None,
    axis_height_m: float,
) -> PreparedView:
    """The per-view stages for view ``index`` of a capture; raises `EdgeError` for a bad frame."""
    vc = cfg.vision
    timer = _Timer()
    roi, detector = _stages(cfg, roi_stage)
    pose = frame_pose(frame, cfg.rig)
    with timer.stage("validate"):
        validate_frame(frame, intr)
        depth = drop_flying_pixels(frame.depth_m)
    with timer.stage("roi"):
        boxes = roi.boxes(depth, intr, pose)
    if not boxes:
        return PreparedView(frame.angle_deg, None, None, None, timer.ms)
    detections = None
    if detector is not None:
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
            correction = level_view(
                view, axis_height_m, vc.belt_search_band_m, vc.plane_tolerance_m, vc.max_refine_deg, rng
            )
    return PreparedView(frame.angle_deg, view, detections, correction, timer.ms)


def _measure(capture: Capture, cfg: StationConfig, roi_stage: RoiStage | None) -> Measurement:
    t_all = time.perf_counter()
    axis_h = capture_axis_height_m(capture.frames, cfg.rig)
    prepared = [
        prepare_view(fr, i, capture.intrinsics, cfg, roi_stage, axis_h) for i, fr in enumerate(capture.frames)
    ]
    return finish(capture.capture_id, capture.intrinsics, prepared, cfg, roi_stage, t_all=t_all)


def finish_measurement(
    capture_id: str,
    intr: Any,
    prepared: list[PreparedView],
    cfg: StationConfig,
    roi_stage: RoiStage | None,
) -> Measurement:
    """Fuse views prepared one by one (`prepare_view`) into a `Measurement`; never raises for bad
    content, like `measure_capture`."""
    with structlog.contextvars.bound_contextvars(capture_id=capture_id):
        try:
            m = finish(capture_id, intr, prepared, cfg, roi_stage)
        except EdgeError as exc:
            m = Measurement(capture_id, "error", reason=ReasonCode.BAD_CAPTURE, message=str(exc))
        _log_outcome(m)
        return m


def finish(
    cid: str,
    intr: Any,
    prepared: list[PreparedView],
    cfg: StationConfig,
    roi_stage: RoiStage | None,
    t_all: float | None = None,
) -> Measurement:
    """Everything after the per-view stages: detector gating, fusion, belt plane, segmentation,
    dimensions and limits.  ``total`` is the per-view stages' time plus this function's."""
    vc = cfg.vision
    t_finish = time.perf_counter()
    timer = _Timer()
    for p in prepared:
        for k, v in p.timings_ms.items():
            timer.ms[k] = timer.ms.get(k, 0.0) + v
    prepared_ms = sum(sum(p.timings_ms.values()) for p in prepared)
    _, detector = _stages(cfg, roi_stage)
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

    def reject(reason: ReasonCode, message: str, **extra: Any) -> Measurement:
        return Measurement(
            cid,
            "rejected",
            reason=reason,
            message=message,
            timings_ms=totals(),
            corrections=corrections,
            **extra,
        )

    if not views:
        return reject(ReasonCode.NO_BAG, "no view shows a bag")
    top_index = int(np.argmin([abs(v.angle_deg) for v in views]))  # the view nearest straight down
    if detector is not None:
        top_view = views[top_index]
        station_box = _box_at_station(detections[top_index], intr, top_view.camera_to_world)
        if station_box is None:
            return reject(
                ReasonCode.NO_BAG, f"the detector finds no bag in the {top_view.angle_deg:g} deg view"
            )
        if station_box.label == "bag_partial":
            return reject(
                ReasonCode.BAG_PARTIAL,
                f"the detector sees the bag cut by the edge of the {top_view.angle_deg:g} deg view",
            )

    with timer.stage("fuse"):
        cloud: FusedCloud = fuse(views)
    with timer.stage("plane"):
        if vc.belt_plane == "calibrated" and vc.belt_plane_coeffs is not None:
            plane = BeltPlane.from_coeffs(vc.belt_plane_coeffs)
        else:
            near = np.abs(cloud.points[:, 2]) < vc.belt_search_band_m
            plane = ransac_plane(cloud.points[near], vc.plane_tolerance_m, rng)
        height = plane.height_m(cloud.points)
    grid = Grid(vc.station_half_length_m, vc.station_half_width_m, vc.grid_mm / 1000.0)
    with timer.stage("segment"):
        seg = segment_bag(cloud.points, height, grid, vc.min_object_height_m)
    if seg.reason == ReasonCode.NO_BAG and seg.others:
        # No bag covers the station centre, but one is cut by the edge of the top view: it is the
        # bag under test, misplaced, rather than an empty station.
        edge_band = 2.0 * grid.cell_m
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
    if n_bag < vc.min_bag_points:
        return reject(
            ReasonCode.TOO_FEW_POINTS,
            f"{n_bag} points on the bag (need {vc.min_bag_points})",
            bag_points=n_bag,
        )
    view = views[top_index]
    sel = bag[cloud.view_index == top_index]
    if _cut_by_image_edge(view, sel, intr.width, intr.height, vc.edge_margin_px):
        return reject(
            ReasonCode.BAG_PARTIAL,
            f"the bag is cut off at the edge of the {view.angle_deg:g} deg view",
            bag_points=n_bag,
        )
    with timer.stage("dimensions"):
        free = free_space(views, cloud, height, plane, vc.stereo_baseline_m)
        dims = apply_scale(
            measure_dimensions(cloud.points[bag], height[bag], grid, vc.shoulder_model, free), vc.scale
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
    m = Measurement(cid, "ok", dims=dims, timings_ms=totals(), corrections=corrections, bag_points=n_bag)
    m.debug = {"cloud": cloud, "bag": bag, "height": height, "views": views, "grid": grid, "plane": plane}
    return m


def apply_scale(dims: BagDimensions, scale: ScaleSection) -> BagDimensions:
    """Dimensions with the calibrated per-axis factors applied (unchanged when uncalibrated)."""
    if scale.is_identity:
        return dims
    return replace(
        dims,
        length_mm=dims.length_mm * scale.length,
        width_mm=dims.width_mm * scale.width,
        height_mm=dims.height_mm * scale.height,
        volume_l=dims.volume_l * scale.length * scale.width * scale.height,
    )


def free_space(
    views: list[ViewPoints],
    cloud: FusedCloud,
    height: np.ndarray,
    plane: BeltPlane,
    baseline_m: float,
) -> list[FreeSpace]:
    """Per view, the belt it saw and where its imagers were, for the free-space bound on the bag's ends."""
    out = []
    for i, view in enumerate(views):
        sel = cloud.view_index == i
        belt = np.abs(height[sel]) < 0.006
        # Every other belt point is plenty for a 1st-percentile bound, at half the cost.
        belt[1::2] = False
        pose = view.camera_to_world
        left = pose[:3, 3]
        right = left + pose[:3, 0] * baseline_m
        imagers = np.stack([left, right])
        imagers[:, 2] = plane.height_m(imagers)
        out.append(FreeSpace(cloud.points[sel][belt][:, :2], imagers))
    return out
