"""Per-view stages: validate a frame, find its region of interest, deproject it to points."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from edge.errors import CaptureError
from edge.vision.capture import CaptureFrame, Intrinsics
from edge.vision.pose import Mat4, transform_points, transform_xyz


@dataclass(frozen=True)
class PixelBox:
    """A region of interest in pixels, half-open: x0 <= u < x1, y0 <= v < y1."""

    x0: int
    y0: int
    x1: int
    y1: int
    label: str = "bag"
    score: float = 1.0

    @property
    def area(self) -> int:
        return max(0, self.x1 - self.x0) * max(0, self.y1 - self.y0)


class RoiStage(Protocol):
    """Finds where the bag is in one view.  Returns boxes (possibly none) and never raises on content."""

    name: str

    def boxes(
        self, depth_m: NDArray[np.float32], intr: Intrinsics, camera_to_world: Mat4
    ) -> list[PixelBox]: ...


@dataclass
class ViewPoints:
    """The valid points of one view inside its ROI: camera frame, world frame and their pixels."""

    angle_deg: float
    cam: NDArray[np.float32]
    world: NDArray[np.float32]
    u: NDArray[np.int32]
    v: NDArray[np.int32]
    left_limit: NDArray[np.int32]  # per image row, the first column with data (the D4xx left band)
    roi: list[PixelBox]
    camera_to_world: Mat4  # updated when the view is levelled


def validate_frame(frame: CaptureFrame, intr: Intrinsics, min_valid_fraction: float = 0.05) -> None:
    """Raise `CaptureError` naming the frame when its depth cannot be measured."""
    d = frame.depth_m
    where = frame.name or f"frame at {frame.angle_deg:g} deg"
    if d.shape != (intr.height, intr.width):
        raise CaptureError(
            f"{where}: depth is {d.shape[1]}×{d.shape[0]}, intrinsics say {intr.width}×{intr.height}"
        )
    # NaN carries through min and max, and an infinity is one of them: two reductions, no mask.
    lo, hi = float(d.min()), float(d.max())
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise CaptureError(f"{where}: depth contains NaN or infinity")
    if lo < 0.0:
        raise CaptureError(f"{where}: depth contains negative values")
    frac = float(np.count_nonzero(d != 0)) / d.size  # a bool count: several times faster than floats
    if frac < min_valid_fraction:
        raise CaptureError(
            f"{where}: only {100 * frac:.1f} % of pixels have depth (need {100 * min_valid_fraction:g} %)"
        )


def left_data_limit(depth_m: NDArray[np.float32]) -> NDArray[np.int32]:
    """Per row, the first column that has data; the width when the row is empty."""
    has = depth_m > 0
    first = np.argmax(has, axis=1).astype(np.int32)
    first[~has.any(axis=1)] = depth_m.shape[1]
    return first


def deproject(
    frame: CaptureFrame,
    intr: Intrinsics,
    camera_to_world: Mat4,
    roi: list[PixelBox],
    min_range_m: float,
    max_range_m: float,
    belt_step: int = 1,
    belt_band_m: float = 0.025,
) -> ViewPoints:
    """Pinhole back-projection of the ROI's valid pixels, with the pass-through range filter.

    With ``belt_step`` > 1, points within ``belt_band_m`` of the belt (z = 0 by the recorded pose)
    keep only every n-th pixel in both directions: the belt is flat and redundant, the bag is not.
    """
    d = frame.depth_m
    mask = (d > min_range_m) & (d < max_range_m)  # the pass-through filter
    if roi:
        inside = np.zeros_like(mask)
        for b in roi:
            inside[max(0, b.y0) : max(0, b.y1), max(0, b.x0) : max(0, b.x1)] = True
        mask &= inside
    else:
        mask[:] = False
    m = np.asarray(camera_to_world, dtype=np.float64)
    if belt_step > 1:
        mask &= _off_belt_or_on_lattice(d, intr, m, belt_step, belt_band_m)
    flat = np.flatnonzero(mask)  # as np.nonzero(mask) and d[mask], without numpy's 2-D indexing
    v, u = np.divmod(flat, d.shape[1])
    x, y, z = _camera_xyz(u, v, np.ravel(d).take(flat), intr)
    cam = np.stack([x, y, z], axis=1)
    world = transform_xyz(m, x, y, z)  # as transform_points(m, cam), from the contiguous columns
    return ViewPoints(
        angle_deg=frame.angle_deg,
        cam=cam,
        world=world,
        u=u.astype(np.int32),
        v=v.astype(np.int32),
        left_limit=left_data_limit(d),
        roi=roi,
        camera_to_world=camera_to_world.copy(),
    )


def _camera_xyz(
    u: NDArray[np.integer], v: NDArray[np.integer], z: NDArray[np.floating], intr: Intrinsics
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Pinhole back-projection of pixels (u, v) at depth z, in float32 (a tenth of a micrometre at
    station ranges, far below the depth noise; half the memory traffic of float64)."""
    z32 = np.asarray(z, np.float32)
    x = (u.astype(np.float32) - np.float32(intr.cx)) * z32 / np.float32(intr.fx)
    y = (v.astype(np.float32) - np.float32(intr.cy)) * z32 / np.float32(intr.fy)
    return x.astype(np.float32, copy=False), y.astype(np.float32, copy=False), z32


# Heights this close to the band's edge by the fast pass are recomputed as `deproject` and
# `transform_points` compute them (the two differ by under a micrometre; the margin is 100 times that).
_BAND_EDGE_MARGIN_M = 1e-4


def _off_belt_or_on_lattice(
    d: NDArray[np.float32], intr: Intrinsics, m: NDArray[np.float64], step: int, band_m: float
) -> NDArray[np.bool_]:
    """Per pixel: off the belt (world height beyond ``band_m`` by the pose ``m``), or on the thinning
    lattice (every ``step``-th pixel in both directions).

    Computed on the whole image, before any pixel is gathered: the kept pixels are then gathered once.
    A pixel's world height is z·g(u, v) + m₂₃, with g fixed by the pose and intrinsics; in float32
    that is two passes over the image.  The few pixels whose height lands within a tenth of a
    millimetre of the band's edge are decided again, each height computed as `deproject` and
    `transform_points` compute it, so the same pixels are kept, bit for bit.
    """
    h, w = d.shape
    gu = ((np.arange(w) - intr.cx) / intr.fx * m[2, 0]).astype(np.float32)
    gv = ((np.arange(h) - intr.cy) / intr.fy * m[2, 1] + m[2, 2]).astype(np.float32)
    zw = np.add(gu, gv[:, None])
    np.multiply(zw, d.astype(np.float32, copy=False), out=zw)
    zw += np.float32(m[2, 3])
    np.abs(zw, out=zw)
    keep = zw > np.float32(band_m + _BAND_EDGE_MARGIN_M)
    edge = np.flatnonzero((zw >= np.float32(band_m - _BAND_EDGE_MARGIN_M)) & ~keep)
    if edge.size:
        x, y, z = _camera_xyz(*np.divmod(edge, w)[::-1], d.ravel()[edge], intr)
        a = m.astype(np.float32)
        keep.ravel()[edge] = np.abs(x * a[2, 0] + y * a[2, 1] + z * a[2, 2] + a[2, 3]) > band_m
    keep[::step, ::step] = True
    return keep


@dataclass
class GeometricRoi:
    """The station volume projected into the view: every pixel that could show the bag."""

    half_length_m: float
    half_width_m: float
    max_height_m: float
    name: str = "geometric"

    def boxes(self, depth_m: NDArray[np.float32], intr: Intrinsics, camera_to_world: Mat4) -> list[PixelBox]:
        hx, hy, hz = self.half_length_m, self.half_width_m, self.max_height_m
        corners = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-0.02, hz)])
        w2c = np.linalg.inv(camera_to_world)
        cam = transform_points(w2c, corners)
        if np.any(cam[:, 2] <= 0.05):
            return [PixelBox(0, 0, intr.width, intr.height, "station")]
        u = intr.fx * cam[:, 0] / cam[:, 2] + intr.cx
        v = intr.fy * cam[:, 1] / cam[:, 2] + intr.cy
        x0, x1 = (
            int(np.clip(np.floor(u.min()), 0, intr.width)),
            int(np.clip(np.ceil(u.max()) + 1, 0, intr.width)),
        )
        y0, y1 = (
            int(np.clip(np.floor(v.min()), 0, intr.height)),
            int(np.clip(np.ceil(v.max()) + 1, 0, intr.height)),
        )
        if x1 <= x0 or y1 <= y0:
            return []
        return [PixelBox(x0, y0, x1, y1, "station")]


_NEIGHBOURS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1))
_K3 = np.ones((3, 3), np.uint8)
# A sorting network for nine values (25 compare-exchanges): sorts nine column arrays elementwise,
# far faster than numpy's per-row sort of an N×9 array.
_NETWORK_9 = (
    (0, 1), (3, 4), (6, 7), (1, 2), (4, 5), (7, 8), (0, 1), (3, 4), (6, 7), (0, 3), (3, 6), (0, 3),
    (1, 4), (4, 7), (1, 4), (2, 5), (5, 8), (2, 5), (1, 3), (5, 7), (2, 6), (4, 6), (2, 4), (2, 3),
    (5, 6),
)  # fmt: skip


def _sort9(cols: list[NDArray[np.float32]]) -> None:
    """Sort nine equal-length arrays elementwise, in place (column k holds the k-th smallest)."""
    for i, j in _NETWORK_9:
        lo = np.minimum(cols[i], cols[j])
        cols[j] = np.maximum(cols[i], cols[j])
        cols[i] = lo


def drop_flying_pixels(depth_m: NDArray[np.float32], step_m: float = 0.02) -> NDArray[np.float32]:
    """Clear pixels that sit between foreground and background at a depth edge.

    A flying pixel differs from the median of the valid pixels of its 3×3 neighbourhood by more than
    ``step_m``; a true edge pixel equals the majority side and is kept.  Empty neighbours do not vote:
    in a sparse image (holes, a voxel-thinned cloud) every pixel next to a hole would otherwise be
    compared with "no data" and dropped.  A pixel with fewer than three valid neighbours is kept, as
    nothing can outvote it.
    """
    import cv2

    d = np.asarray(depth_m, dtype=np.float32)  # read only: the result is a copy
    valid = d > 0
    out = d.copy()
    # Valid pixels per 3×3 neighbourhood, 0..9, counted exactly in bytes.
    count = cv2.boxFilter(valid.view(np.uint8), -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    med = cv2.medianBlur(d, 3)
    out[(count == 9) & (cv2.absdiff(d, med) > step_m)] = 0.0
    # Where a neighbour is empty, the median of the valid ones decides (3 or more of them).  That
    # median lies between the neighbourhood's lowest and highest valid depth, so a pixel whose
    # neighbourhood spans no more than the step is kept without sorting it (most of a hole's rim).
    no_data_high = d + cv2.threshold(d, 0.0, np.inf, cv2.THRESH_BINARY_INV)[1]  # +inf where no data
    spread = cv2.dilate(d, _K3) - cv2.erode(no_data_high, _K3)
    flat = np.flatnonzero(valid & (count < 9) & (count > 2) & (spread > step_m))
    if flat.size:
        w = d.shape[1]
        # No data sorts last: +inf where there is none, and beyond the image.
        pad = cv2.copyMakeBorder(no_data_high, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=np.inf).ravel()
        centre = flat + (flat // w) * 2 + (w + 2) + 1  # the same pixels in the padded image
        cols = [pad.take(centre + dy * (w + 2) + dx) for dy, dx in _NEIGHBOURS]
        _sort9(cols)
        nb = np.stack(cols, axis=1).ravel()
        # Median of the first `n_valid` sorted values (the valid ones), per row of nine.
        n_valid = count.ravel()[flat].astype(np.int64)
        base = np.arange(flat.size) * 9
        lo = nb.take(base + (n_valid - 1) // 2)
        hi = nb.take(base + n_valid // 2)
        m = np.where(n_valid % 2 == 1, lo, 0.5 * (lo + hi))
        bad = flat[np.abs(d.ravel()[flat] - m) > step_m]
        out.ravel()[bad] = 0.0
    return out
