"""Point clouds of one view (PLY, PCD) back into the depth image the camera saw.

A cloud exported by a depth camera is that camera's depth image deprojected, often thinned by a voxel
grid on the way.  Projecting it back through a pinhole gives the view the pipeline measures: each pixel
keeps the nearest point on its ray, as the camera would have.  Without given intrinsics the pixel
pitch is the cloud's own angular point spacing (about one point per pixel where the cloud has data),
and the image spans the rays the cloud covers, so its edges are where the camera's field of view ended.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from edge.vision.capture import Intrinsics
from edge.vision.recordings.base import CloudAxes, ReadOptions, RecordedView, RecordingError

MIN_POINTS = 500
MAX_SIDE_PX = 4096


def read_cloud_points(
    path: Path, axes: CloudAxes = "auto"
) -> tuple[NDArray[np.float64], NDArray[np.uint8] | None, str]:
    """(N×3 points in the OpenCV camera frame, N×3 RGB or None, the axes it was read with)."""
    import open3d as o3d

    try:
        pcd = o3d.io.read_point_cloud(path, format="auto", print_progress=False)
    except (RuntimeError, OSError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: not a readable point cloud ({exc})") from None
    pts = np.asarray(pcd.points, dtype=np.float64)
    if pts.shape[0] == 0:
        raise RecordingError(f"{path}: no points (empty, corrupt, or not a {path.suffix[1:].upper()} file)")
    finite = np.all(np.isfinite(pts), axis=1)
    if not finite.all():
        pts = pts[finite]
    if pts.shape[0] < MIN_POINTS:
        raise RecordingError(f"{path}: only {pts.shape[0]} finite points (a view needs {MIN_POINTS})")
    colors = None
    if pcd.has_colors():
        c = np.asarray(pcd.colors, dtype=np.float64)[finite]
        colors = np.clip(np.rint(c * 255.0), 0, 255).astype(np.uint8)
    if axes == "auto":
        axes = "opengl" if float(np.median(pts[:, 2])) < 0.0 else "opencv"
    if axes == "opengl":
        pts = pts * np.array([1.0, -1.0, -1.0])
    ahead = pts[:, 2] > 1e-3
    if float(ahead.mean()) < 0.9:
        raise RecordingError(
            f"{path}: {100 * (1 - float(ahead.mean())):.0f} % of the points are not in front of the camera "
            f"with {axes} axes; is this one camera's view in its own frame? (try --axes)"
        )
    pts = pts[ahead]
    colors = colors[ahead] if colors is not None else None
    return pts, colors, axes


def estimate_intrinsics(points_cam: NDArray[np.float64]) -> Intrinsics:
    """A pinhole whose pixel pitch is the cloud's median angular point spacing.

    Where the cloud is densest (near the camera) a pixel then holds about one point; farther away, where
    a voxel-thinned cloud is sparser in angle, some pixels stay empty, as holes in a real depth image do.
    The image spans the rays the cloud covers, the principal point where the optical axis is.
    """
    import open3d as o3d

    a = points_cam[:, 0] / points_cam[:, 2]
    b = points_cam[:, 1] / points_cam[:, 2]
    rays = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.stack([a, b, np.zeros_like(a)], axis=1)))
    spacing = np.asarray(rays.compute_nearest_neighbor_distance())
    spacing = spacing[spacing > 0]
    if spacing.size == 0:
        raise RecordingError(
            "every point of the cloud lies on one ray; give the intrinsics with --intrinsics"
        )
    pitch = float(np.median(spacing))
    lo_a, hi_a = np.percentile(a, [0.05, 99.95])
    lo_b, hi_b = np.percentile(b, [0.05, 99.95])
    f = 1.0 / pitch
    width = math.ceil((hi_a - lo_a) * f) + 1
    height = math.ceil((hi_b - lo_b) * f) + 1
    if width > MAX_SIDE_PX or height > MAX_SIDE_PX or width < 16 or height < 16:
        raise RecordingError(
            f"the cloud's rays span {width}×{height} pixels at its own point spacing "
            f"(allowed 16..{MAX_SIDE_PX}); give the camera's intrinsics with --intrinsics"
        )
    return Intrinsics(
        width, height, round(f, 3), round(f, 3), round(float(-lo_a * f), 3), round(float(-lo_b * f), 3)
    )


def project_to_depth(
    points_cam: NDArray[np.float64], intr: Intrinsics, colors: NDArray[np.uint8] | None = None
) -> tuple[NDArray[np.float32], NDArray[np.uint8] | None, int]:
    """Z-buffer the points into a depth image (nearest point per pixel); (depth, colour, points used)."""
    z = points_cam[:, 2]
    u = np.rint(intr.fx * points_cam[:, 0] / z + intr.cx).astype(np.int64)
    v = np.rint(intr.fy * points_cam[:, 1] / z + intr.cy).astype(np.int64)
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    u, v, z = u[inside], v[inside], z[inside]
    flat = v * intr.width + u
    order = np.lexsort((z, flat))  # per pixel, nearest first
    flat_sorted = flat[order]
    first = np.ones(flat_sorted.size, bool)
    first[1:] = flat_sorted[1:] != flat_sorted[:-1]
    keep = order[first]
    depth = np.zeros(intr.width * intr.height, np.float32)
    depth[flat[keep]] = z[keep].astype(np.float32)
    color = None
    if colors is not None:
        cimg = np.zeros((intr.width * intr.height, 3), np.uint8)
        cimg[flat[keep]] = colors[inside][keep]
        color = cimg.reshape(intr.height, intr.width, 3)
    return depth.reshape(intr.height, intr.width), color, int(keep.size)


def read_cloud_view(path: Path, options: ReadOptions) -> RecordedView:
    """One view from a PLY or PCD point cloud (see the module docstring)."""
    pts, colors, axes = read_cloud_points(path, options.axes)
    intr = options.intrinsics or estimate_intrinsics(pts)
    depth, color, used = project_to_depth(pts, intr, colors)
    if used < MIN_POINTS:
        raise RecordingError(
            f"{path}: only {used} points fall inside the {intr.width}×{intr.height} image "
            "of the given intrinsics"
        )
    notes = (
        f"point cloud, {axes} axes, {pts.shape[0]} points, {used} kept (nearest per pixel)",
        "intrinsics given"
        if options.intrinsics
        else f"intrinsics estimated from the point spacing: fx {intr.fx:g}",
    )
    return RecordedView(depth, intr, str(path), color=color, notes=notes)
