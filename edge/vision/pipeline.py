"""The measurement pipeline: capture in, dimensions (or a reasoned rejection) out.

Stages are plain functions in their own modules; this module only orders them, times them and turns
their findings into a `Measurement`.  Every measurement's log lines carry its capture id.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import structlog
from numpy.typing import NDArray

from edge.errors import CaptureError, EdgeError
from edge.results import ReasonCode, ResultStatus
from edge.vision.capture import Capture, CaptureFrame, CaptureManifest
from edge.vision.config import MeasureSettings, RigSection, VisionSection
from edge.vision.dimensions import BagDimensions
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
from edge.vision.fused import (
    Belt,
    Rejection,
    bag_dimensions,
    bag_refused,
    belt_plane,
    belt_tolerance_m,
    gate,
    misplaced,
)
from edge.vision.measurement import Measurement, log_outcome, with_verdict
from edge.vision.noise import DepthNoise, depth_noise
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


class FrameHead(Protocol):
    """What the capture-wide stages read of a frame before its images: its angle and recorded pose
    (a `CaptureFrame`, or a manifest's entry)."""

    @property
    def angle_deg(self) -> float: ...

    @property
    def camera_to_world(self) -> Mat4 | None: ...


def frame_pose(frame: FrameHead, rig: RigSection) -> Mat4:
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


def capture_axis_height_m(frames: Sequence[FrameHead], rig: RigSection) -> float:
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
            tolerance = belt_tolerance_m(
                vc.plane_tolerance_m, noise.at_median_range(view.cam[:, 2].compress(near))
            )
            correction = level_view(
                view, axis_height_m, vc.belt_search_band_m, tolerance, vc.max_refine_deg, rng, near
            )
    return PreparedView(frame.angle_deg, view, detections, correction, timer.ms)


def _measure(capture: Capture, settings: MeasureSettings, roi_stage: RoiStage | None) -> Measurement:
    return _measure_frames(
        capture.capture_id, capture.intrinsics, capture.frames, iter(capture.frames), capture.extra,
        settings, roi_stage,
    )  # fmt: skip


def _measure_frames(
    cid: str,
    intr: Any,
    heads: Sequence[FrameHead],
    frames: Iterator[CaptureFrame],
    extra: dict[str, Any],
    settings: MeasureSettings,
    roi_stage: RoiStage | None,
) -> Measurement:
    """`measure_capture`'s core: ``heads`` are the frames' angles and poses, ``frames`` yields the
    frames themselves in the same order, each prepared (and let go) before the next is asked for."""
    t_all = time.perf_counter()
    prepared, noise = prepare_views(intr, heads, frames, extra, settings, roi_stage)
    return finish(cid, intr, prepared, settings, roi_stage, t_all=t_all, noise=noise)


def prepare_views(
    intr: Any,
    heads: Sequence[FrameHead],
    frames: Iterator[CaptureFrame],
    extra: dict[str, Any],
    settings: MeasureSettings,
    roi_stage: RoiStage | None,
) -> tuple[list[PreparedView], DepthNoise]:
    """Every view through the per-view stages, one after the other as the station prepares them (the
    detector on the top view only), and the capture's depth noise; `finish` takes both."""
    axis_h = capture_axis_height_m(heads, settings.rig)
    noise = depth_noise(settings.vision.depth_noise_mm_at_1m, extra)
    top_angle = top_view_angle_deg([h.angle_deg for h in heads])
    prepared = [
        prepare_view(fr, i, intr, settings, roi_stage, axis_h, noise, fr.angle_deg == top_angle)
        for i, fr in enumerate(frames)
    ]
    return prepared, noise


def measure_manifest(
    manifest: CaptureManifest, settings: MeasureSettings, roi: RoiStage | None = None
) -> Measurement:
    """`measure_capture` on a capture directory opened with `open_capture`, its frames decoded one at
    a time as they are measured (the same result as on the loaded capture).  Bad content is a
    `failed`/`rejected` result, as there; an image that will not decode raises its `CaptureError`,
    as `read_capture` would have."""
    cid = manifest.capture_id
    if roi is None:
        from edge.vision.roi import make_roi

        roi = make_roi(settings.vision)
    unreadable: list[CaptureError] = []

    def frames() -> Iterator[CaptureFrame]:
        try:
            yield from manifest.frames()
        except CaptureError as exc:
            unreadable.append(exc)
            raise

    with structlog.contextvars.bound_contextvars(capture_id=cid):
        try:
            m = _measure_frames(
                cid, manifest.intrinsics, manifest.entries, frames(), manifest.extra, settings, roi
            )
        except EdgeError as exc:
            if unreadable:
                raise unreadable[0] from None
            m = Measurement(cid, ResultStatus.FAILED, reason=ReasonCode.BAD_CAPTURE, message=str(exc))
        log_outcome(m)
        return m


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


def _verdict(
    detector: RoiStage | None, kept: list[PreparedView], top_index: int, top: ViewPoints, intr: Any
) -> str | None:
    """The detector's verdict on the top view: a second opinion, never the judge (docs/detector.md)."""
    if detector is None or kept[top_index].detections is None:
        return None
    station_box = _box_at_station(kept[top_index].detections or [], intr, top.camera_to_world)
    return "no_bag" if station_box is None else station_box.label


@dataclass(frozen=True)
class _Fused:
    """What the stages on the fused cloud measured of a bag that passed every check."""

    cloud: FusedCloud
    belt: Belt
    grid: Grid
    bag: NDArray[np.bool_]
    dims: BagDimensions


def _measure_fused(
    views: list[ViewPoints],
    top: ViewPoints,
    top_index: int,
    intr: Any,
    vc: VisionSection,
    noise: DepthNoise,
    timer: _Timer,
) -> _Fused | Rejection:
    """Fusion, belt plane, segmentation, the bag's checks, dimensions and gates, timed per stage."""
    with timer.stage("fuse"):
        cloud: FusedCloud = fuse(views)
    with timer.stage("plane"):
        belt = belt_plane(cloud, vc, noise, np.random.default_rng(vc.seed))
    # Objects stand clear of the belt's own noise (and of what a floor that is not flat adds to it).
    min_height = max(vc.min_object_height_m, 3.5 * belt.sigma_m)
    grid = Grid(vc.station_half_length_m, vc.station_half_width_m, vc.grid_mm / 1000.0)
    with timer.stage("segment"):
        above = np.flatnonzero(belt.height > min_height)
        seg_grid = segmentation_grid(grid, point_spacing_m(cloud.points, among=above))
        seg = segment_bag(cloud.points, belt.height, seg_grid, min_height, belt_band_m=belt.band_m)
    if seg.reason == ReasonCode.NO_BAG and seg.others:
        off_centre = misplaced(seg, seg_grid.cell_m, grid, cloud, top, top_index, intr, vc)
        if off_centre is not None:
            return off_centre
    if seg.reason != ReasonCode.NONE or seg.bag_mask is None:
        return Rejection(seg.reason, seg.message)
    # The detector's boxes gate the capture (above) but do not trim the bag: a box edge is where the
    # detector found the bag, not a measurement, and a large bag's boxes fall short of its ends.
    bag = seg.bag_mask
    refused = bag_refused(bag, cloud, top, top_index, intr, vc)
    if refused is not None:
        return refused
    with timer.stage("dimensions"):
        dims = bag_dimensions(cloud, views, belt, bag, grid, vc, noise)
    gated = gate(dims, vc, int(bag.sum()))
    if gated is not None:
        return gated
    return _Fused(cloud, belt, grid, bag, dims)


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
    corrections: list[ViewCorrection] = [p.correction for p in kept if p.correction is not None]

    def totals() -> dict[str, float]:
        out = dict(timer.ms)
        end = (time.perf_counter() - t_all) * 1000.0 if t_all is not None else None
        out["total"] = end if end is not None else prepared_ms + (time.perf_counter() - t_finish) * 1000.0
        return out

    if not views:
        return with_verdict(
            Measurement(cid, ResultStatus.REJECTED, reason=ReasonCode.NO_BAG, message="no view shows a bag",
                        timings_ms=totals(), corrections=corrections), None)  # fmt: skip
    top_index = int(np.argmin([abs(v.angle_deg) for v in views]))  # the view nearest straight down
    top = views[top_index]
    verdict = _verdict(detector, kept, top_index, top, intr)

    def reject(r: Rejection) -> Measurement:
        m = Measurement(
            cid, ResultStatus.REJECTED, reason=r.reason, message=r.message, timings_ms=totals(),
            corrections=corrections, **r.extra,
        )  # fmt: skip
        return with_verdict(m, verdict)

    got = _measure_fused(views, top, top_index, intr, vc, noise, timer)
    if isinstance(got, Rejection):
        return reject(got)
    ok = Measurement(cid, ResultStatus.OK, dims=got.dims, timings_ms=totals(), corrections=corrections,
                     bag_points=int(got.bag.sum()))  # fmt: skip
    m = with_verdict(ok, verdict)
    m.debug = dict(cloud=got.cloud, bag=got.bag, height=got.belt.height, views=views, grid=got.grid,
                   plane=got.belt.plane)  # fmt: skip
    return m
