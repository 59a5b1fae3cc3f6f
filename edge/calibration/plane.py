"""Belt plane calibration: fit the plane of an empty belt from one or more captures.

The points are taken exactly as the pipeline sees them (same poses, same per-view levelling), so the
coefficients drop straight into ``vision.belt_plane_coeffs``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.errors import CalibrationError, PipelineError
from edge.vision.capture import Capture, CaptureFrame
from edge.vision.config import RigSection, VisionSection
from edge.vision.frames import PixelBox, deproject, drop_flying_pixels, validate_frame
from edge.vision.fuse import level_view
from edge.vision.pipeline import frame_pose, rail_axis_height_m
from edge.vision.plane import BeltPlane, ransac_plane

MAX_OBJECT_FRACTION = 0.01  # more of the central belt than this standing above it: not empty
MAX_FIT_POINTS = 400_000


@dataclass
class BeltView:
    """One view's belt points in the pipeline's world frame, with their pixels."""

    capture: str
    angle_deg: float
    world: NDArray[np.floating]
    u: NDArray[np.int32]
    v: NDArray[np.int32]
    width: int
    height: int


@dataclass
class PlaneCalibration:
    coeffs: list[float]
    rms_mm: float
    p95_mm: float
    max_mm: float
    tilt_about_x_deg: float
    tilt_about_y_deg: float
    points: int
    per_view_rms_mm: dict[str, float] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return {
            "coeffs": [round(c, 9) for c in self.coeffs],
            "residuals": {
                "rms_mm": round(self.rms_mm, 3),
                "p95_mm": round(self.p95_mm, 3),
                "max_mm": round(self.max_mm, 3),
            },
            "tilt_about_x_deg": round(self.tilt_about_x_deg, 4),
            "tilt_about_y_deg": round(self.tilt_about_y_deg, 4),
            "points": self.points,
            "per_view_rms_mm": {k: round(v, 3) for k, v in self.per_view_rms_mm.items()},
        }


def belt_views(
    capture: Capture, rig: RigSection, vc: VisionSection, rng: np.random.Generator
) -> list[BeltView]:
    """The station's belt points of every view, posed and levelled as the pipeline would."""
    intr = capture.intrinsics
    poses = [frame_pose(fr, rig) for fr in capture.frames]
    axis_h = rail_axis_height_m(poses, rig.axis_height_m)
    out = []
    for fr, pose in zip(capture.frames, poses, strict=True):
        validate_frame(fr, intr)
        work = CaptureFrame(fr.angle_deg, drop_flying_pixels(fr.depth_m), pose, name=fr.name)
        view = deproject(
            work, intr, pose, [PixelBox(0, 0, intr.width, intr.height)], vc.min_range_m, vc.max_range_m
        )
        if vc.refine_views:
            try:
                level_view(view, axis_h, vc.belt_search_band_m, vc.plane_tolerance_m, vc.max_refine_deg, rng)
            except PipelineError as exc:
                raise CalibrationError(f"{capture.capture_id}: {exc}") from None
        w = view.world
        sel = (
            (np.abs(w[:, 0]) < vc.station_half_length_m)
            & (np.abs(w[:, 1]) < vc.station_half_width_m)
            & (np.abs(w[:, 2]) < 0.5)
        )
        out.append(
            BeltView(
                capture.capture_id, fr.angle_deg, w[sel], view.u[sel], view.v[sel], intr.width, intr.height
            )
        )
    return out


def solve_plane(views: list[BeltView], vc: VisionSection, rng: np.random.Generator) -> PlaneCalibration:
    """The belt plane through every view's belt points, refusing a belt that is not empty."""
    if not views:
        raise CalibrationError("plane calibration: no views")
    pts = np.concatenate([v.world for v in views])
    near = pts[np.abs(pts[:, 2]) < vc.belt_search_band_m]
    if near.shape[0] > MAX_FIT_POINTS:
        near = near[rng.choice(near.shape[0], MAX_FIT_POINTS, replace=False)]
    try:
        plane = ransac_plane(near, vc.plane_tolerance_m, rng, iterations=250, polish_points=24_000)
    except PipelineError as exc:
        raise CalibrationError(f"plane calibration: {exc}") from None
    for v in views:
        h = plane.height_m(v.world)
        centre = (np.abs(v.world[:, 0]) < 0.4 * vc.station_half_length_m) & (
            np.abs(v.world[:, 1]) < 0.4 * vc.station_half_width_m
        )
        if not centre.any():
            continue
        frac = float(np.mean(h[centre] > vc.min_object_height_m))
        if frac > MAX_OBJECT_FRACTION:
            raise CalibrationError(
                f"{v.capture}: the belt is not empty in the {v.angle_deg:g} deg view "
                f"({100 * frac:.1f} % of the "
                f"station centre stands more than {vc.min_object_height_m * 1000:.0f} mm above the belt); "
                "clear the belt and capture again"
            )
    per_view: dict[str, float] = {}
    all_res = []
    for v in views:
        h = plane.height_m(v.world)
        on = np.abs(h) < vc.plane_tolerance_m * 2.0
        per_view[f"{v.capture}@{v.angle_deg:g}"] = (
            float(np.sqrt(np.mean(h[on] ** 2))) * 1000.0 if on.any() else 0.0
        )
        all_res.append(h[on])
    res = np.abs(np.concatenate(all_res)) * 1000.0
    nx, ny, nz = plane.normal
    return PlaneCalibration(
        coeffs=[nx, ny, nz, plane.d],
        rms_mm=float(np.sqrt(np.mean(res**2))),
        p95_mm=float(np.percentile(res, 95)),
        max_mm=float(res.max()),
        tilt_about_x_deg=plane.tilt_about_x_deg,
        tilt_about_y_deg=math.degrees(math.atan2(nx, nz)),
        points=int(res.size),
        per_view_rms_mm=per_view,
    )


def residual_image(view: BeltView, plane: BeltPlane) -> NDArray[np.float32]:
    """Per pixel, the height above the calibrated plane in mm (NaN where the view has no belt point)."""
    img = np.full((view.height, view.width), np.nan, np.float32)
    img[view.v, view.u] = plane.height_m(view.world) * 1000.0
    return img
