"""Rig calibration: rail radius, axis height and per-angle offsets from views of a reference box.

The rail turns the camera about one axis, so its mechanical angle deviation (the paper's main error
source) is a rotation of the whole view about that axis.  Each view is registered against two rigid
features of the scene, both measured in the *camera* frame, so nothing the rig model believes leaks in:

- the belt plane: its normal in camera coordinates is the camera's true rail angle, and the camera's
  distance to it is ``h + R·cos θ`` (h = axis height, R = radius);
- the reference box's flat top: seen from every view, its centre must land on one world Y, which
  ``R·sin θ + (offset of the top centre from the camera, rotated to world)`` must agree on.

Both are linear in (R, h) once the true angles are known, so one least-squares solve over all views of
all captures gives R, h and one box position per capture; the residuals say how well it all fits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.calibration.views import frame_points
from edge.errors import CalibrationError, PipelineError
from edge.vision.capture import Capture
from edge.vision.config import RigSection, VisionSection
from edge.vision.plane import fit_plane_lsq, ransac_plane
from edge.vision.pose import rig_camera_to_world

BELT_BAND_M = 0.15  # the belt is searched within ±this of z = 0 under the (uncalibrated) rig model
MIN_TOP_ABOVE_BELT_M = 0.02
TOP_BAND_M = 0.004
MIN_BELT_POINTS = 2000
MIN_TOP_POINTS = 300
# Least-squares weights ~ 1/σ: a belt plane fitted to 10⁵ points is good to a fraction of a millimetre,
# while a top's centre from its visible extent carries a few millimetres of edge-visibility bias.
BELT_WEIGHT = 1.0
TOP_WEIGHT = 0.1


@dataclass(frozen=True)
class ViewObservation:
    """What one view says about its camera, measured in the camera frame."""

    nominal_deg: float
    angle_deg: float  # true rail angle, from the belt normal
    tilt_x_deg: float  # belt normal's lean along camera X (a camera twisted on its mount); not corrected
    belt_distance_m: float  # camera centre to the belt plane
    belt_rms_mm: float
    belt_points: int
    top_height_mm: float  # the reference top above the belt, as this view sees it
    top_y_rel_m: float  # world-Y offset of the top's centre from the camera centre
    top_x_m: float  # world X of the top's centre (camera X is world X)
    top_points: int


@dataclass(frozen=True)
class CaptureObservation:
    capture: str
    views: tuple[ViewObservation, ...]


@dataclass
class RigCalibration:
    """The solved rig, with the residuals that say how much to trust it."""

    radius_m: float
    axis_height_m: float
    angle_offsets_deg: dict[str, float]
    offset_spread_deg: dict[str, float]  # std of the per-capture offsets at each angle (0 with one capture)
    residuals: dict[str, float]
    captures: int
    box_y_m: list[float] = field(default_factory=list)
    views: list[dict[str, Any]] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        return {
            "kind": "rig",
            "radius_m": round(self.radius_m, 6),
            "axis_height_m": round(self.axis_height_m, 6),
            "angle_offsets_deg": {k: round(v, 4) for k, v in self.angle_offsets_deg.items()},
            "offset_spread_deg": {k: round(v, 4) for k, v in self.offset_spread_deg.items()},
            "residuals": {k: round(v, 3) for k, v in self.residuals.items()},
            "captures": self.captures,
            "views": self.views,
        }


def angle_key(angle_deg: float) -> str:
    """The key of a nominal angle in `rig.angle_offsets_deg` (e.g. ``"-60"``)."""
    return f"{angle_deg:g}"


def area_centroid(
    x_m: NDArray[np.float64], y_m: NDArray[np.float64], cell_m: float = 0.004
) -> tuple[float, float]:
    """Centroid of the area the points cover (not of the points, whose density follows perspective)."""
    x0, y0 = float(x_m.min()), float(y_m.min())
    ix = ((x_m - x0) / cell_m).astype(np.int32)
    iy = ((y_m - y0) / cell_m).astype(np.int32)
    grid = np.zeros((int(iy.max()) + 3, int(ix.max()) + 3), np.uint8)
    grid[iy + 1, ix + 1] = 1
    closed = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA])) if n > 1 else 0
    rows, cols = np.nonzero(labels == biggest)
    return x0 + (float(cols.mean()) - 0.5) * cell_m, y0 + (float(rows.mean()) - 0.5) * cell_m


def _reference_top(
    height: NDArray[np.float64],
    w: NDArray[np.float64],
    in_station: NDArray[np.bool_],
    vision: VisionSection,
    where: str,
) -> tuple[float, NDArray[np.bool_]]:
    """The reference box's flat top: its height above the belt and its points.  The box is looked for
    at the station centre, away from the side guards; the flat top is the most populated height
    (sides and shoulders spread over many heights)."""
    above = in_station & (height > MIN_TOP_ABOVE_BELT_M)
    central = (np.abs(w[:, 0]) < 0.5 * vision.station_half_length_m) & (
        np.abs(w[:, 1]) < 0.5 * vision.station_half_width_m
    )
    if int((above & central).sum()) < MIN_TOP_POINTS:
        raise CalibrationError(
            f"{where}: no reference object on the belt (put the box at the station centre)"
        )
    hc = height[above & central]
    hist, edges = np.histogram(hc, bins=np.arange(MIN_TOP_ABOVE_BELT_M, float(hc.max()) + 0.004, 0.002))
    peak = 0.5 * (edges[int(np.argmax(hist))] + edges[int(np.argmax(hist)) + 1])
    top_h = float(np.median(hc[np.abs(hc - peak) < 2.0 * TOP_BAND_M]))
    top = above & (np.abs(height - top_h) < TOP_BAND_M)
    if int(top.sum()) < MIN_TOP_POINTS:
        raise CalibrationError(
            f"{where}: the reference object has no flat top ({int(top.sum())} points on it)"
        )
    return top_h, top


def observe_view(
    capture: Capture, index: int, rig: RigSection, vision: VisionSection, rng: np.random.Generator
) -> ViewObservation:
    """Belt plane and reference top of one frame, in camera coordinates."""
    frame = capture.frames[index]
    where = f"{capture.capture_id}: view at {frame.angle_deg:g} deg"
    guess = rig_camera_to_world(
        frame.angle_deg + rig.offset_for(frame.angle_deg), rig.radius_m, rig.axis_height_m
    )
    pts = frame_points(frame, capture.intrinsics, guess, vision.min_range_m, vision.max_range_m)
    w = pts.world
    in_station = (np.abs(w[:, 0]) < vision.station_half_length_m) & (
        np.abs(w[:, 1]) < vision.station_half_width_m
    )
    near = in_station & (np.abs(w[:, 2]) < BELT_BAND_M)
    if int(near.sum()) < MIN_BELT_POINTS:
        raise CalibrationError(
            f"{where}: only {int(near.sum())} belt points where the configured rig puts the belt "
            f"(need {MIN_BELT_POINTS}); rig.radius_m and rig.axis_height_m must be within about "
            f"{BELT_BAND_M * 1000:.0f} mm of the rail as built"
        )
    try:
        rough = ransac_plane(w[near], vision.plane_tolerance_m, rng, iterations=250, polish_points=24_000)
    except PipelineError as exc:
        raise CalibrationError(f"{where}: {exc}") from None
    on_belt = near & (np.abs(rough.height_m(w)) < vision.plane_tolerance_m * 0.75)
    n, d = fit_plane_lsq(pts.cam[on_belt])
    if d < 0:  # the camera is above the belt: orient the normal towards it
        n, d = -n, -d
    belt_res = pts.cam[on_belt] @ n + d
    angle = math.degrees(math.atan2(float(n[1]), float(-n[2])))
    tilt = math.degrees(math.asin(float(np.clip(n[0], -1.0, 1.0))))

    height = pts.cam @ n + d
    top_h, top = _reference_top(height, w, in_station, vision, where)
    t = math.radians(angle)
    c = pts.cam[top]
    y_rel = -math.cos(t) * c[:, 1] - math.sin(t) * c[:, 2]
    top_x, top_y = area_centroid(c[:, 0], y_rel)
    return ViewObservation(
        nominal_deg=frame.angle_deg,
        angle_deg=angle,
        tilt_x_deg=tilt,
        belt_distance_m=float(d),
        belt_rms_mm=float(np.sqrt(np.mean(belt_res**2))) * 1000.0,
        belt_points=int(on_belt.sum()),
        top_height_mm=top_h * 1000.0,
        top_y_rel_m=top_y,
        top_x_m=top_x,
        top_points=int(top.sum()),
    )


def observe_capture(
    capture: Capture, rig: RigSection, vision: VisionSection, rng: np.random.Generator | None = None
) -> CaptureObservation:
    """Observe every view of one capture of the reference box."""
    gen = rng if rng is not None else np.random.default_rng(vision.seed)
    views = tuple(observe_view(capture, i, rig, vision, gen) for i in range(len(capture.frames)))
    return CaptureObservation(capture.capture_id, views)


def _system(
    observations: list[CaptureObservation],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.str_]]:
    """The weighted least-squares system in (R, h, y_rel per capture): each view gives a belt row
    (h + R cos θ = distance to the belt) and a top row (R sin θ + y_rel = the box's world Y)."""
    n_cap = len(observations)
    rows: list[NDArray[np.float64]] = []
    rhs: list[float] = []
    kinds: list[str] = []
    for ci, obs in enumerate(observations):
        for v in obs.views:
            t = math.radians(v.angle_deg)
            row = np.zeros(2 + n_cap)
            row[0], row[1] = math.cos(t), 1.0
            rows.append(row * BELT_WEIGHT)
            rhs.append(v.belt_distance_m * BELT_WEIGHT)
            kinds.append("belt")
            row = np.zeros(2 + n_cap)
            row[0], row[2 + ci] = math.sin(t), -1.0
            rows.append(row * TOP_WEIGHT)
            rhs.append(-v.top_y_rel_m * TOP_WEIGHT)
            kinds.append("top")
    return np.array(rows), np.array(rhs), np.array(kinds)


def _residuals(
    observations: list[CaptureObservation],
    res_mm: NDArray[np.float64],
    kinds: NDArray[np.str_],
    spread: dict[str, float],
) -> dict[str, float]:
    views = [v for o in observations for v in o.views]
    heights = [np.ptp([v.top_height_mm for v in o.views]) for o in observations]
    xs = [np.ptp([v.top_x_m for v in o.views]) * 1000.0 for o in observations]
    return {
        "belt_distance_rms_mm": float(np.sqrt(np.mean(res_mm[kinds == "belt"] ** 2))),
        "belt_distance_max_mm": float(np.max(np.abs(res_mm[kinds == "belt"]))),
        "top_y_rms_mm": float(np.sqrt(np.mean(res_mm[kinds == "top"] ** 2))),
        "top_y_max_mm": float(np.max(np.abs(res_mm[kinds == "top"]))),
        "top_height_spread_max_mm": float(max(heights)),
        "top_x_spread_max_mm": float(max(xs)),
        "belt_plane_rms_mm": float(np.mean([v.belt_rms_mm for v in views])),
        "camera_tilt_x_max_deg": float(max(abs(v.tilt_x_deg) for v in views)),
        "offset_spread_max_deg": float(max(spread.values())),
    }


def _per_view(observations: list[CaptureObservation]) -> list[dict[str, Any]]:
    return [
        {
            "capture": o.capture,
            "nominal_deg": v.nominal_deg,
            "angle_deg": round(v.angle_deg, 4),
            "belt_distance_m": round(v.belt_distance_m, 5),
            "top_height_mm": round(v.top_height_mm, 2),
            "tilt_x_deg": round(v.tilt_x_deg, 3),
            "belt_points": v.belt_points,
            "top_points": v.top_points,
        }
        for o in observations
        for v in o.views
    ]


def solve_rig(observations: list[CaptureObservation]) -> RigCalibration:
    """Radius, axis height and per-angle offsets that best explain every observed view."""
    if not observations:
        raise CalibrationError("rig calibration: no captures")
    views = [v for o in observations for v in o.views]
    nominal = sorted({v.nominal_deg for v in views})
    cosines = {round(math.cos(math.radians(v.angle_deg)), 3) for v in views}
    if len(nominal) < 2 or len(cosines) < 2:
        raise CalibrationError(
            "rig calibration needs views at two or more rail angles with different tilts "
            "(e.g. -60, 0, 60 deg); "
            f"got {', '.join(f'{a:g}' for a in nominal)} deg"
        )
    a, b, kinds = _system(observations)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    radius, axis_h = float(sol[0]), float(sol[1])
    if not (0.1 < radius < 5.0) or not math.isfinite(axis_h):
        raise CalibrationError(
            f"rig calibration: implausible fit (radius {radius:.3f} m, axis height {axis_h:.3f} m)"
        )
    res_mm = (a @ sol - b) * 1000.0 / np.where(kinds == "belt", BELT_WEIGHT, TOP_WEIGHT)
    offsets: dict[str, float] = {}
    spread: dict[str, float] = {}
    for ang in nominal:
        offs = np.array([v.angle_deg - v.nominal_deg for v in views if v.nominal_deg == ang])
        offsets[angle_key(ang)] = float(offs.mean())
        spread[angle_key(ang)] = float(offs.std(ddof=1)) if offs.size > 1 else 0.0
    residuals = _residuals(observations, res_mm, kinds, spread)
    return RigCalibration(
        radius,
        axis_h,
        offsets,
        spread,
        residuals,
        len(observations),
        [float(y) for y in sol[2:]],
        _per_view(observations),
    )
