"""Where an imported view's camera was: the station's world frame built from the floor it looks at.

A recording made away from the station has no rig pose.  The floor (or belt) the object stands on
gives the world's Z (its normal, towards the camera) and height zero; world X is the camera's X laid
onto the floor, as on the rig, where camera X is the rail axis; the origin, the station centre, is
put under an object standing on the floor (or where the optical axis meets the floor): by default the
largest one in view, since that is what a station looking at this scene would have under it; a smaller
object nearer the middle does not hide a bigger one cut off at the image edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.capture import Intrinsics
from edge.vision.plane import dominant_plane
from edge.vision.pose import Mat4
from edge.vision.recordings.base import RecordingError

#: object: under the largest object in view; nearest: under the object nearest where the camera looks;
#: axis: where the optical axis meets the floor.
StationCentre = Literal["object", "nearest", "axis"]

OBJECT_MIN_HEIGHT_M = 0.02
OBJECT_CELL_M = 0.01
OBJECT_MIN_POINTS = 50


@dataclass(frozen=True)
class FloorPlane:
    """n·p + d = 0 in the camera frame, n a unit normal pointing to the camera's side (d > 0)."""

    normal: tuple[float, float, float]
    d: float
    rms_m: float
    inliers: int

    def height_m(self, points_cam: NDArray[np.float64]) -> NDArray[np.float64]:
        return points_cam @ np.asarray(self.normal) + self.d


def depth_points(depth_m: NDArray[np.float32], intr: Intrinsics, step: int = 1) -> NDArray[np.float64]:
    """Camera-frame points of a depth image's valid pixels (every ``step``-th pixel each way)."""
    d = depth_m[::step, ::step]
    v, u = np.nonzero(d > 0)
    z = d[v, u].astype(np.float64)
    u = u * step
    v = v * step
    return np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], axis=1)


def _refine(
    points: NDArray[np.float64], n: NDArray[np.float64], d: float, first_tol_m: float
) -> tuple[NDArray[np.float64], float, NDArray[np.bool_]]:
    """Least-squares polish of a plane on its inliers, trimming to 2.5 × the inliers' RMS twice."""
    inl = np.abs(points @ n + d) < first_tol_m
    for _ in range(3):
        q = points[inl]
        if q.shape[0] < 3:
            break
        c = q.mean(axis=0)
        _, vecs = np.linalg.eigh((q - c).T @ (q - c))
        n = vecs[:, 0]
        d = float(-n @ c)
        dist = points @ n + d
        rms = float(np.sqrt(np.mean(dist[inl] ** 2)))
        inl = np.abs(dist) < max(2.5 * rms, 0.002)
    if d < 0:  # the camera (the origin) must be on the positive side
        n, d = -n, -d
    return n, d, inl


def fit_floor(points_cam: NDArray[np.float64], seed: int = 0, where: str = "recording") -> FloorPlane:
    """The dominant plane of the points, refined: the floor when the floor fills most of the view."""
    if points_cam.shape[0] < 200:
        raise RecordingError(f"{where}: only {points_cam.shape[0]} points to find the floor in (need 200)")
    sample = points_cam
    if sample.shape[0] > 60_000:
        sample = sample[:: sample.shape[0] // 60_000 + 1]
    n0, d0 = dominant_plane(sample, 0.02, np.random.default_rng(seed), iterations=1000)
    n, d, inl = _refine(sample, n0, d0, 0.02)
    frac = float(np.mean(np.abs(sample @ n + d) < 0.02))
    if frac < 0.2:
        raise RecordingError(
            f"{where}: no floor plane: the largest plane holds only {100 * frac:.0f} % of the points "
            "(give an empty-floor recording with --floor, or the pose with --pose)"
        )
    rms = float(np.sqrt(np.mean((sample[inl] @ n + d) ** 2)))
    return FloorPlane((float(n[0]), float(n[1]), float(n[2])), d, rms, int(inl.sum()))


def floor_near(
    points_cam: NDArray[np.float64], floor: FloorPlane, centre_cam: NDArray[np.float64], radius_m: float
) -> FloorPlane:
    """The floor refitted on its own points within ``radius_m`` of ``centre_cam``.

    A stereo floor seen out to a few metres is not one plane (it sags by centimetres far away); the
    station measures against the floor the object stands on, not the average over the whole view.
    """
    n = np.asarray(floor.normal)
    h = points_cam @ n + floor.d
    rel = points_cam - centre_cam
    horiz = rel - np.outer(rel @ n, n)
    near = (np.linalg.norm(horiz, axis=1) < radius_m) & (np.abs(h) < 0.05)
    if int(near.sum()) < 200:
        return floor
    q = points_cam[near]
    n2, d2, inl = _refine(q, n, floor.d, 0.02)
    rms = float(np.sqrt(np.mean((q[inl] @ n2 + d2) ** 2)))
    return FloorPlane((float(n2[0]), float(n2[1]), float(n2[2])), d2, rms, int(inl.sum()))


def noise_mm_at_1m(points_cam: NDArray[np.float64], floor: FloorPlane) -> float:
    """The camera's depth noise figure (σ at 1 m, mm) read off the floor: each floor point's distance
    from the plane, taken back along its ray and divided by its range squared (σ(z) = k·z²), robustly."""
    n = np.asarray(floor.normal)
    dist = floor.height_m(points_cam)
    on = np.abs(dist) < max(3.0 * floor.rms_m, 0.005)
    p = points_cam[on]
    r = np.linalg.norm(p, axis=1)
    cos_inc = np.abs(p @ n) / np.maximum(r, 1e-9)
    k = np.abs(dist[on]) / (np.maximum(cos_inc, 0.2) * p[:, 2] ** 2)
    return float(1.4826 * np.median(k) * 1000.0) if k.size else 0.0


def _floor_axes(floor: FloorPlane) -> NDArray[np.float64]:
    """Rows: world X, Y, Z in camera coordinates."""
    z = np.asarray(floor.normal)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x) < 0.2:
        raise RecordingError(
            "the camera's X axis is nearly along the floor normal; give the pose with --pose"
        )
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def _axis_hit(floor: FloorPlane) -> NDArray[np.float64]:
    nz = floor.normal[2]
    if nz > -0.05:  # the optical axis must point down at the floor
        raise RecordingError("the camera's optical axis does not meet the floor; use --centre object")
    return np.array([0.0, 0.0, -floor.d / nz])


def _pick_object(
    xy: NDArray[np.float64],
    h: NDArray[np.float64],
    ref_xy: NDArray[np.float64],
    search_radius_m: float | None,
    pick: Literal["largest", "nearest"],
) -> NDArray[np.float64] | None:
    """The footprint centre of the object `object_centre` picks among the points above the floor
    (floor-plane ``xy``, heights ``h``), or None."""
    lo = xy.min(axis=0)
    idx = np.floor((xy - lo) / OBJECT_CELL_M).astype(np.int64)
    shape = (int(idx[:, 1].max()) + 1, int(idx[:, 0].max()) + 1)
    grid = np.zeros(shape, np.uint8)
    grid[idx[:, 1], idx[:, 0]] = 1
    closed = np.asarray(cv2.morphologyEx(grid, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)), np.uint8)
    n, labels = cv2.connectedComponents(closed, connectivity=8)
    lab = labels[idx[:, 1], idx[:, 0]]
    best: tuple[float, NDArray[np.float64]] | None = None
    for k in range(1, n):
        member = lab == k
        if int(member.sum()) < OBJECT_MIN_POINTS:
            continue
        centre_xy = 0.5 * (xy[member].min(axis=0) + xy[member].max(axis=0))
        dist = float(np.linalg.norm(centre_xy - ref_xy))
        if search_radius_m is not None and dist > search_radius_m:
            continue
        cells = np.unique(idx[member, 1] * shape[1] + idx[member, 0])
        cell_h = np.zeros(shape[0] * shape[1])
        np.maximum.at(cell_h, idx[member, 1] * shape[1] + idx[member, 0], h[member])
        volume = float(cell_h[cells].sum())
        score = -volume if pick == "largest" else dist
        if best is None or score < best[0]:
            best = (score, centre_xy)
    return None if best is None else best[1]


def object_centre(
    points_cam: NDArray[np.float64],
    floor: FloorPlane,
    near_cam: NDArray[np.float64],
    *,
    search_radius_m: float | None = None,
    pick: Literal["largest", "nearest"] = "largest",
) -> NDArray[np.float64] | None:
    """The floor point under the middle of an object standing on the floor, or None.

    Objects are what stands clearly above the floor's own noise (4 × its RMS, at least 3 cm), in
    connected 1 cm cells of at least 50 points, within ``search_radius_m`` of ``near_cam`` (None:
    anywhere in view).
    ``largest`` takes the one with the most volume (texture and seams on a stereo floor read as thin
    low streaks, a box as a block); ``nearest`` the one closest to ``near_cam``.
    """
    axes = _floor_axes(floor)
    h = floor.height_m(points_cam)
    threshold = max(0.03, 4.0 * floor.rms_m)
    sel = h > threshold
    above, h_above = points_cam[sel], h[sel]
    if above.shape[0] < OBJECT_MIN_POINTS:
        return None
    xy = above @ axes[:2].T
    ref_xy = near_cam @ axes[:2].T
    if search_radius_m is not None:
        keep = np.linalg.norm(xy - ref_xy, axis=1) < search_radius_m + 0.5
        above, h_above, xy = above[keep], h_above[keep], xy[keep]
        if above.shape[0] < OBJECT_MIN_POINTS:
            return None
    best = _pick_object(xy, h_above, ref_xy, search_radius_m, pick)
    if best is None:
        return None
    centre_xy = best
    foot = -floor.d * np.asarray(floor.normal)  # the floor point nearest the camera
    foot_xy = foot @ axes[:2].T
    out: NDArray[np.float64] = (
        foot + (centre_xy[0] - foot_xy[0]) * axes[0] + (centre_xy[1] - foot_xy[1]) * axes[1]
    )
    return out


def pose_from_floor(
    floor: FloorPlane,
    points_cam: NDArray[np.float64],
    intr: Intrinsics,
    centre: StationCentre = "object",
    station_radius_m: float = 0.7,
) -> tuple[Mat4, FloorPlane, str]:
    """Camera-to-world pose with the floor as the belt (z = 0), the floor it used, and how the centre
    was chosen.  The floor is refitted around the station centre (`floor_near`) before the pose is made."""
    on_object = centre in ("object", "nearest")
    how = (
        "under the largest object in view"
        if centre == "object"
        else "under the object nearest the view's middle"
    )
    aim = _axis_hit(floor) if floor.normal[2] < -0.05 else -floor.d * np.asarray(floor.normal)
    origin = None
    if on_object:
        origin = object_centre(points_cam, floor, aim, pick="largest" if centre == "object" else "nearest")
    if origin is None:
        origin = _axis_hit(floor)
        how = "where the optical axis meets the floor" + (
            " (no object stands on the floor)" if on_object else ""
        )
    local = floor_near(points_cam, floor, origin, station_radius_m)
    if on_object:
        again = object_centre(points_cam, local, origin, search_radius_m=0.3, pick="nearest")
        origin = again if again is not None else origin
    else:
        origin = _axis_hit(local)
    # Put the origin on the refitted floor.
    n = np.asarray(local.normal)
    origin = origin - (origin @ n + local.d) * n
    axes = _floor_axes(local)
    m = np.eye(4)
    m[:3, :3] = axes
    m[:3, 3] = -axes @ origin
    return m, local, how


def rail_angle_deg(camera_to_world: Mat4) -> float:
    """The rail angle a pose corresponds to: its optical axis's tilt about world X (rig convention)."""
    d = camera_to_world[:3, 2]
    return float(math.degrees(math.atan2(-d[1], -d[2])))
