"""Pose math for the rig: where the camera is at a rail angle, and rigid-transform checks.

World frame: origin on the belt surface directly below the rail's rotation axis, Z up, X along the
rotation axis, right-handed.  Camera frame: OpenCV (X right, Y down, Z forward).
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

Mat4 = NDArray[np.float64]


def rig_camera_to_world(angle_deg: float, radius_m: float, axis_height_m: float) -> Mat4:
    """Camera-to-world pose of a camera at ``angle_deg`` on the rail, looking at the rotation axis.

    The camera sits at (0, R sin θ, h + R cos θ); its X is world X, its Z points at (0, 0, h).
    """
    t = math.radians(angle_deg)
    s, c = math.sin(t), math.cos(t)
    m = np.eye(4)
    m[:3, 0] = (1.0, 0.0, 0.0)
    m[:3, 1] = (0.0, -c, s)
    m[:3, 2] = (0.0, -s, -c)
    m[:3, 3] = (0.0, radius_m * s, axis_height_m + radius_m * c)
    return m


def rotation_about_axis(delta_deg: float, axis_height_m: float) -> Mat4:
    """World-frame rotation by ``delta_deg`` about the rail axis (the line y = 0, z = h along X).

    Positive turns +Y toward +Z (right-handed about +X), so a camera at rail angle θ ends up at θ − δ.
    """
    t = math.radians(delta_deg)
    s, c = math.sin(t), math.cos(t)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    pivot = np.array([0.0, 0.0, axis_height_m])
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = pivot - rot @ pivot
    return m


def rigid_problem(m: NDArray[np.floating], tol: float = 1e-4) -> str | None:
    """Why ``m`` is not a finite rigid 4×4 transform, or None when it is."""
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (4, 4):
        return f"must be 4×4, got shape {a.shape}"
    if not np.all(np.isfinite(a)):
        return "contains NaN or infinity"
    if not np.allclose(a[3], (0.0, 0.0, 0.0, 1.0), atol=tol):
        return f"last row must be [0, 0, 0, 1], got {a[3].tolist()}"
    r = a[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-3):
        return "rotation part is not orthonormal (scaled or sheared)"
    if np.linalg.det(r) < 0:
        return "rotation part is a reflection (determinant −1)"
    return None


Real = TypeVar("Real", np.float32, np.float64)


def _as_real(pts: NDArray[np.floating]) -> NDArray[Any]:
    p = np.asarray(pts)
    return p if p.dtype == np.float32 else p.astype(np.float64, copy=False)


def transform_points(m: NDArray[np.floating], pts: NDArray[Real]) -> NDArray[Real]:
    """Apply a 4×4 transform to N×3 points, in their precision: float32 stays float32 (the pipeline's
    points), anything else is float64."""
    p = _as_real(pts)
    return transform_xyz(m, p[:, 0], p[:, 1], p[:, 2])


def transform_xyz(
    m: NDArray[np.floating], x: NDArray[Real], y: NDArray[Real], z: NDArray[Real]
) -> NDArray[Real]:
    """`transform_points` of the points whose coordinates are ``x``, ``y``, ``z`` (three arrays, each
    best contiguous): the same arithmetic, without reading a strided N×3 array column by column."""
    a = np.asarray(m, dtype=x.dtype)
    out = np.empty((x.shape[0], 3), x.dtype)
    for i in range(3):  # column by column: no BLAS threads for a 3×3 product
        out[:, i] = x * a[i, 0] + y * a[i, 1] + z * a[i, 2] + a[i, 3]
    return out


def rotate_about_x_in_place(m: NDArray[np.floating], pts: NDArray[Real]) -> None:
    """`transform_points` for a transform that leaves X alone (a turn about an axis along X, such as
    `rotation_about_axis`), in place: Y and Z as `transform_points` computes them, X kept."""
    a = np.asarray(m, dtype=np.float64)
    if not np.array_equal(a[0], (1.0, 0.0, 0.0, 0.0)) or a[1, 0] != 0.0 or a[2, 0] != 0.0:
        raise ValueError("rotate_about_x_in_place: the transform moves X")
    a = a.astype(pts.dtype)
    y, z = pts[:, 1], pts[:, 2]
    y_new = y * a[1, 1] + z * a[1, 2] + a[1, 3]
    pts[:, 2] = y * a[2, 1] + z * a[2, 2] + a[2, 3]
    pts[:, 1] = y_new
