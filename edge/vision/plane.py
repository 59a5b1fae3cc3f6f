"""Belt plane: seeded RANSAC with a least-squares polish, and per-view levelling against it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.errors import PipelineError
from edge.vision.rows import rows


@dataclass(frozen=True)
class BeltPlane:
    """Plane n·p + d = 0 with unit normal pointing up (n_z > 0)."""

    normal: tuple[float, float, float]
    d: float
    inliers: int = 0
    rms_m: float = 0.0

    def height_m(self, pts: NDArray[np.floating]) -> NDArray[np.floating]:
        """Signed height of points above the plane: x·a + y·b + z·c + d, summed in that order and in the
        points' precision (the plane's coefficients are Python floats), with one temporary reused."""
        a, b, c = (float(v) for v in self.normal)
        h = pts[:, 0] * a
        t = pts[:, 1] * b
        h += t
        np.multiply(pts[:, 2], c, out=t)
        h += t
        h += float(self.d)
        return h

    @property
    def tilt_about_x_deg(self) -> float:
        """How far the plane is rolled about the world X axis (the rail axis)."""
        _, ny, nz = self.normal
        return math.degrees(math.atan2(ny, nz))

    @staticmethod
    def from_coeffs(coeffs: list[float]) -> BeltPlane:
        a, b, c, d = (float(x) for x in coeffs)
        n = math.sqrt(a * a + b * b + c * c)
        if not math.isfinite(n) or n < 1e-9:
            raise PipelineError(f"calibrated belt plane {coeffs} has no normal")
        if c < 0:
            a, b, c, d = -a, -b, -c, -d
        return BeltPlane((a / n, b / n, c / n), d / n)


# Points the least-squares polish runs on: thousands of belt points at 1–4 mm of noise fix a plane to a
# few hundredths of a millimetre, so 12 000 do as well as 24 000 (issue 16: the accuracy bench moved by
# under 0.1 mm RMSE, docs/benchmarks.md) at half the cost.
POLISH_POINTS = 12_000


def fit_plane_lsq(pts: NDArray[np.floating], max_points: int = 20000) -> tuple[NDArray[np.float64], float]:
    """Least-squares plane (unit normal up, offset) through ``pts``, on a regular subsample if large."""
    if pts.shape[0] > max_points:
        pts = pts[:: pts.shape[0] // max_points + 1]
    # Column by column: numpy's axis-0 mean of an N×3 array is a slow strided reduction.
    c = np.array([pts[:, i].mean(dtype=np.float64) for i in range(3)])
    q = pts - c  # float64 whatever the points' type: the scatter sums thousands of squares
    _, vecs = np.linalg.eigh(q.T @ q)  # 3×3 scatter matrix: its smallest eigenvector is the normal
    n = vecs[:, 0]
    if n[2] < 0:
        n = -n
    return n, float(-n @ c)


def _sample(
    pts: NDArray[np.floating],
    max_sample: int,
    rng: np.random.Generator,
    among: NDArray[np.intp] | None = None,
) -> NDArray[np.floating]:
    """At most ``max_sample`` random rows of ``pts`` (of its rows ``among``, when given), without
    replacement; all of them when there are no more."""
    n = pts.shape[0] if among is None else among.shape[0]
    if n <= max_sample:
        return pts if among is None else rows(pts, among)
    pick = rng.choice(n, max_sample, replace=False)
    return rows(pts, pick if among is None else among[pick])


def _candidates(
    sample: NDArray[np.floating], iterations: int, rng: np.random.Generator
) -> tuple[NDArray[np.floating], NDArray[np.floating], NDArray[np.bool_]]:
    """RANSAC's candidate planes through random point triples: unit normals (where the triple is not
    degenerate, ``ok``), and a point of each."""
    idx = rng.integers(0, sample.shape[0], size=(iterations, 3))
    a, b, c = sample[idx[:, 0]], sample[idx[:, 1]], sample[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n[ok] /= norm[ok, None]
    return n, a, ok


def ransac_plane(
    pts: NDArray[np.floating],
    tolerance_m: float,
    rng: np.random.Generator,
    iterations: int = 120,
    max_sample: int = 6000,
    max_tilt_deg: float = 20.0,
    polish_points: int = POLISH_POINTS,
    among: NDArray[np.intp] | None = None,
) -> BeltPlane:
    """The dominant near-horizontal plane in ``pts``: the best of ``iterations`` candidates scored on a
    sample of ``max_sample`` points, polished by least squares on a regular subsample of about
    ``polish_points``.  ``among``: the candidates are these rows of ``pts`` (the same plane as from
    ``pts[among]``, without gathering every one of them)."""
    n_pts = pts.shape[0] if among is None else among.shape[0]
    if n_pts < 50:
        raise PipelineError(f"belt plane: only {n_pts} candidate points (need 50)")
    sample = _sample(pts, max_sample, rng, among)
    n, a, ok = _candidates(sample, iterations, rng)
    n[n[:, 2] < 0] *= -1
    ok &= n[:, 2] > math.cos(math.radians(max_tilt_deg))
    if not ok.any():
        raise PipelineError("belt plane: no near-horizontal plane among the candidate points")
    n, a = n[ok], a[ok]
    d = -np.sum(n * a, axis=1)
    best = int(np.argmax(_inlier_counts(sample, n, d, tolerance_m)))
    # Polish on a regular subsample of all candidates: plenty for three parameters, and fast.
    if among is None:
        polish = pts if n_pts <= polish_points else pts[:: n_pts // polish_points + 1]
        polish = np.ascontiguousarray(polish)  # selected from twice below: `rows` is fast on contiguous rows
    else:
        polish = rows(pts, among if n_pts <= polish_points else among[:: n_pts // polish_points + 1])
    inl = rows(polish, np.abs(_dot(polish, n[best]) + d[best]) < tolerance_m)
    normal, off = fit_plane_lsq(inl)
    inl = rows(polish, np.abs(_dot(polish, normal) + off) < tolerance_m * 0.75)
    if inl.shape[0] >= 3:
        normal, off = fit_plane_lsq(inl)
    rms = float(np.sqrt(np.mean((_dot(inl, normal) + off) ** 2))) if inl.shape[0] else 0.0
    n_inliers = int(inl.shape[0] * n_pts / max(polish.shape[0], 1))
    return BeltPlane((float(normal[0]), float(normal[1]), float(normal[2])), off, n_inliers, rms)


def _inlier_counts(
    sample: NDArray[np.floating], n: NDArray[np.floating], d: NDArray[np.floating], tolerance_m: float
) -> NDArray[np.int32]:
    """How many of ``sample`` lie within ``tolerance_m`` of each candidate plane n·p + d = 0.

    One row of distances per candidate, in place; OpenCV compares and sums the rows (255 per inlier):
    the same counts as numpy's ``count_nonzero(dist < tol, axis=1)`` at under half the cost."""
    dist = n @ sample.T
    dist += d[:, None]
    np.abs(dist, out=dist)
    inlier = cv2.compare(dist, tolerance_m, cv2.CMP_LT)  # type: ignore[call-overload]  # a scalar: OpenCV takes it
    counts: NDArray[np.int32] = cv2.reduce(inlier, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel() // 255
    return counts


def _dot(pts: NDArray[np.floating], n: NDArray[np.floating]) -> NDArray[np.floating]:
    """pts · n without BLAS threads (which only cost time on N×3 data)."""
    return pts[:, 0] * n[0] + pts[:, 1] * n[1] + pts[:, 2] * n[2]


def dominant_plane(
    pts: NDArray[np.float64],
    tolerance_m: float,
    rng: np.random.Generator,
    iterations: int = 500,
    max_sample: int = 20000,
) -> tuple[NDArray[np.float64], float]:
    """The plane (unit normal, offset: n·p + d = 0) holding the most of ``pts`` within ``tolerance_m``,
    whatever its tilt: seeded numpy RANSAC, so the same points always give the same plane (Open3D's
    `segment_plane` runs threads and does not)."""
    if pts.shape[0] < 50:
        raise PipelineError(f"plane: only {pts.shape[0]} points (need 50)")
    sample = _sample(pts, max_sample, rng)
    n, a, ok = _candidates(sample, iterations, rng)
    if not ok.any():
        raise PipelineError("plane: the points are collinear")
    n, a = n[ok], a[ok]
    d = -np.sum(n * a, axis=1)
    counts = np.zeros(n.shape[0], np.int64)
    for start in range(0, n.shape[0], 100):  # in blocks: a sample × iterations matrix can be large
        dist = np.abs(sample @ n[start : start + 100].T + d[start : start + 100])
        counts[start : start + 100] = (dist < tolerance_m).sum(axis=0)
    best = int(np.argmax(counts))
    return n[best], float(d[best])
