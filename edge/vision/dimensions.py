"""Dimensions from the bag's points: L and W from a minimum-area rectangle, H above the belt, volume.

The footprint rectangle is yaw-invariant (the paper's axis-aligned bounds are not).  The bag's ends
that face along the rail axis are seen only at grazing angles, so their last centimetres lose their
depth; `shoulder_extension_mm` recovers them from the shape of the shoulder that *is* seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.segment import Grid, height_map


@dataclass(frozen=True)
class BagDimensions:
    length_mm: float
    width_mm: float
    height_mm: float
    volume_l: float
    yaw_deg: float  # direction of the length axis from world X, in (-90, 90]
    centre_xy_m: tuple[float, float]
    corners_xy_m: tuple[tuple[float, float], ...]  # the fitted footprint rectangle
    extensions_mm: tuple[float, float, float, float]  # added at -L, +L, -W, +W ends


def _axis_frame(footprint_xy: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Centre and angle (rad) of the minimum-area rectangle of the footprint cells."""
    (cx, cy), (w, h), ang = cv2.minAreaRect(footprint_xy.astype(np.float32))
    theta = math.radians(ang)
    if h > w:
        theta += math.pi / 2
    return np.array([cx, cy]), theta


def _fit_circle(u: NDArray[np.float64], z: NDArray[np.float64]) -> tuple[float, float, float] | None:
    """Least-squares (Kåsa) circle through profile points: centre u, centre z, radius."""
    a = np.stack([u, z, np.ones_like(u)], axis=1)
    b = u**2 + z**2
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    cu, cz = sol[0] / 2.0, sol[1] / 2.0
    r2 = sol[2] + cu**2 + cz**2
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return float(cu), float(cz), float(math.sqrt(r2))


def side_edge_m(along_m: NDArray[np.float64], h_m: NDArray[np.float64], top_m: float) -> tuple[float, float]:
    """Outermost position of one side (m from the centre) and the lowest relative height seen there.

    Per height band the side's position is a high quantile of the points near the band's outside,
    which follows the surface rather than the noise tail that the plain maximum would.
    """
    rel = h_m / top_m
    bands: list[tuple[float, float, int]] = []
    for lo in np.arange(0.05, 0.95, 0.075):
        m = (rel >= lo) & (rel < lo + 0.075)
        if int(m.sum()) < 20:
            continue
        a = along_m[m]
        outer = a[a > a.max() - 0.010]
        if outer.size >= 5:
            bands.append((float(lo), float(np.percentile(outer, 75)), int(m.sum())))
    if not bands:
        return (float(np.percentile(along_m, 99.5)) if along_m.size else 0.0), 1.0
    best = max(p for _, p, _ in bands)
    # The lowest well-populated band: below the bulge when the side itself was seen; a few stray
    # grazing points low on the side do not count.
    dense = max(60, int(0.15 * float(np.median([n for _, _, n in bands]))))
    reached = [lo for lo, _, n in bands if n >= dense]
    return best, (min(reached) if reached else 1.0)


def shoulder_extension_mm(
    along_m: NDArray[np.float64], h_m: NDArray[np.float64], top_m: float, edge_m: float, low_rel: float
) -> float:
    """How far past the last seen point the side goes, from the curvature of the shoulder that is seen.

    A side facing along the rail axis is seen only down to where its slope turns grazing.  The seen
    shoulder is fitted with a circle; the side continues along it until it is vertical (the bulge).
    When the data already reach the lower half of the bag, the bulge was seen and nothing is added.
    """
    if along_m.size < 50 or top_m <= 0 or low_rel <= SEEN_BELOW_REL[0]:
        return 0.0
    # The top profile: highest surface point per 2 mm of outward position, over the shoulder.
    start = edge_m - 0.5 * top_m
    sel = along_m > start
    if int(sel.sum()) < 30:
        return 0.0
    bins = np.floor((along_m[sel] - start) / 0.002).astype(np.int64)
    hv = h_m[sel]
    us, zs = [], []
    for b in np.unique(bins):
        m = bins == b
        if int(m.sum()) >= 4:
            us.append(start + (b + 0.5) * 0.002)
            zs.append(float(np.percentile(hv[m], 90)))
    if len(us) < 6:
        return 0.0
    u, z = np.asarray(us), np.asarray(zs)
    slope = np.gradient(z, u)
    # Only the curved shoulder: below the flat top, where the surface already falls away.
    sh = (z < 0.97 * top_m) & (slope < -0.25)
    if int(sh.sum()) < 4:
        return 0.0
    fit = _fit_circle(u[sh], z[sh])
    if fit is None:
        return 0.0
    cu, _, r = fit
    r = min(r, 0.6 * top_m)
    ext = (cu + r) - edge_m
    return float(np.clip(ext, 0.0, 0.2 * r)) * 1000.0


@dataclass(frozen=True)
class FreeSpace:
    """Belt points one view saw, and where its two imagers were: their rays cannot pass through the bag."""

    belt_xy_m: NDArray[np.float64]
    imagers_m: NDArray[np.float64]  # 2×3: left (depth origin) and right imager centres, world frame


BULGE_REL = 0.4
# Dense data down to the first relative height: the side was seen past its bulge; stopping at the
# second or higher: it was lost on the shoulder.  Between, partly.
SEEN_BELOW_REL = (0.2, 0.45)
# Incidence at a side's bulge from its best imager: measured up to the first, lost past the second
# (the D4xx loses depth from ~67° and has none past ~75°).
GRAZING_SEEN_DEG = 60.0
GRAZING_LOST_DEG = 75.0


def free_space_bound_m(
    free: list[FreeSpace],
    centre: NDArray[np.float64],
    axis: NDArray[np.float64],
    across: NDArray[np.float64],
    edge_m: float,
    half_band_m: float,
    bulge_m: float,
) -> float | None:
    """How far out along ``axis`` the bag's bulge can reach, given the belt the cameras saw beyond it.

    A belt point P seen from an imager C means the segment C–P is empty; at the bulge height z_b
    that segment sits at u_P + (u_C − u_P)·z_b/z_C, which bounds the bag's outermost point.
    """
    bounds: list[NDArray[np.float64]] = []
    for fs in free:
        if fs.belt_xy_m.size == 0:
            continue
        rel = fs.belt_xy_m - centre
        u, v = rel @ axis, rel @ across
        beyond = (u > edge_m) & (u < edge_m + 0.15)
        if int(beyond.sum()) < 10:
            continue
        for cam in fs.imagers_m:
            f = bulge_m / float(cam[2])
            c_rel = cam[:2] - centre
            uq = u[beyond] + (float(c_rel @ axis) - u[beyond]) * f
            vq = v[beyond] + (float(c_rel @ across) - v[beyond]) * f
            ok = np.abs(vq) < half_band_m
            if int(ok.sum()) >= 5:
                bounds.append(uq[ok])
    if not bounds:
        return None
    return float(np.percentile(np.concatenate(bounds), 1.0))


def height_map_volume_l(hmap: NDArray[np.float64], cell_m: float) -> float:
    """Volume under the height map (litres), its empty cells inside the footprint filled from around."""
    filled = np.isfinite(hmap)
    if not filled.any():
        return 0.0
    inside = cv2.morphologyEx(filled.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8)) > 0
    h = np.nan_to_num(hmap, nan=0.0).astype(np.float32)
    # Normalised convolution: each hole takes the mean height of the filled cells around it.
    num = cv2.blur(h, (7, 7))
    den = cv2.blur(filled.astype(np.float32), (7, 7))
    holes = inside & ~filled
    h[holes] = num[holes] / np.maximum(den[holes], 1e-6)
    return float(np.clip(h[inside], 0.0, None).sum()) * cell_m**2 * 1000.0


def missed_fraction(
    free: list[FreeSpace] | None,
    bulge_xy_m: NDArray[np.float64],
    normal_xy: NDArray[np.float64],
    bulge_z_m: float,
) -> float:
    """How much of a side's bulge the cameras missed, 0..1, from the best view's incidence angle.

    A side seen by some imager at less than GRAZING_SEEN_DEG from its normal was measured where it
    bulges; one that every imager sees beyond GRAZING_LOST_DEG lost its last centimetres (a side
    facing along the rail axis, since the cameras ride in the rail's Y–Z plane).
    """
    if not free:
        return 0.0
    p = np.array([bulge_xy_m[0], bulge_xy_m[1], bulge_z_m])
    n = np.array([normal_xy[0], normal_xy[1], 0.0])
    best = -1.0
    for fs in free:
        for cam in fs.imagers_m:
            v = cam - p
            best = max(best, float(n @ v) / max(float(np.linalg.norm(v)), 1e-9))
    incidence = math.degrees(math.acos(float(np.clip(best, -1.0, 1.0))))
    return float(np.clip((incidence - GRAZING_SEEN_DEG) / (GRAZING_LOST_DEG - GRAZING_SEEN_DEG), 0.0, 1.0))


def measure_dimensions(
    bag_xyz: NDArray[np.float64],
    bag_h: NDArray[np.float64],
    grid: Grid,
    use_shoulder_model: bool = True,
    free: list[FreeSpace] | None = None,
) -> BagDimensions:
    """L, W, H, volume and yaw of the isolated bag's points (world frame, heights above the belt)."""
    hmap, _ = height_map(bag_xyz[:, :2], bag_h, grid)
    filled = np.isfinite(hmap)
    rows, cols = np.nonzero(filled)
    cells_xy = grid.centres(rows, cols)
    centre, theta = _axis_frame(cells_xy)
    ax = np.array([math.cos(theta), math.sin(theta)])
    ay = np.array([-math.sin(theta), math.cos(theta)])
    rel = bag_xyz[:, :2] - centre
    pu, pv = rel @ ax, rel @ ay
    # Height: a high percentile of the locally averaged height map (normalised convolution, so empty
    # cells of a sparse map neither count nor drag their neighbours down).
    h = np.nan_to_num(hmap, nan=0.0).astype(np.float32)
    f = filled.astype(np.float32)
    smooth = cv2.blur(h, (7, 7)) / np.maximum(cv2.blur(f, (7, 7)), 1e-6)
    top_m = float(np.percentile(smooth[filled], 98.0))
    q_u = np.percentile(pu, [1.0, 99.0])
    q_v = np.percentile(pv, [1.0, 99.0])
    core_v = np.abs(pv - q_v.mean()) < 0.3 * (q_v[1] - q_v[0])
    core_u = np.abs(pu - q_u.mean()) < 0.3 * (q_u[1] - q_u[0])
    sides = (
        (-pu[core_v], bag_h[core_v]),
        (pu[core_v], bag_h[core_v]),
        (-pv[core_u], bag_h[core_u]),
        (pv[core_u], bag_h[core_u]),
    )
    edges = [side_edge_m(a, h, top_m) for a, h in sides]
    exts = [0.0, 0.0, 0.0, 0.0]
    if use_shoulder_model:
        dirs = ((-ax, ay, q_v), (ax, ay, q_v), (-ay, ax, q_u), (ay, ax, q_u))
        for i, ((e, low), (d_axis, d_across, q)) in enumerate(zip(edges, dirs, strict=True)):
            c_side = centre + d_across * float(np.mean(q))
            # Two findings must agree: the data stop on the shoulder, and no imager faces the bulge.
            seen_low = (low - SEEN_BELOW_REL[0]) / (SEEN_BELOW_REL[1] - SEEN_BELOW_REL[0])
            missed = float(np.clip(seen_low, 0.0, 1.0)) * missed_fraction(
                free, c_side + d_axis * e, d_axis, BULGE_REL * top_m
            )
            if missed == 0.0:
                continue
            # The seen shoulder, continued to vertical, is a lower bound; the free space an upper one.
            lower = shoulder_extension_mm(sides[i][0], sides[i][1], top_m, e, low)
            bound = None
            if free:
                bound = free_space_bound_m(
                    free, c_side, d_axis, d_across, e, 0.12 * float(q[1] - q[0]), BULGE_REL * top_m
                )
            if bound is not None:
                upper = float(np.clip(bound - e, 0.0, 0.3 * top_m)) * 1000.0
                exts[i] = missed * 0.5 * (lower + max(upper, lower))
            else:
                exts[i] = missed * lower
    lo_u, hi_u = -edges[0][0], edges[1][0]
    lo_v, hi_v = -edges[2][0], edges[3][0]
    length = (hi_u - lo_u) * 1000.0 + exts[0] + exts[1]
    width = (hi_v - lo_v) * 1000.0 + exts[2] + exts[3]
    mid = centre + ax * (0.5 * (lo_u + hi_u)) + ay * (0.5 * (lo_v + hi_v))
    if width > length:
        length, width = width, length
        theta += math.pi / 2
        exts = [exts[2], exts[3], exts[0], exts[1]]
    yaw = (math.degrees(theta) + 90.0) % 180.0 - 90.0
    volume_l = height_map_volume_l(hmap, grid.cell_m)
    a2 = np.array([math.cos(theta), math.sin(theta)])
    b2 = np.array([-math.sin(theta), math.cos(theta)])
    hl, hw = length / 2000.0, width / 2000.0
    corners = tuple(
        (float(p[0]), float(p[1]))
        for p in (mid + sx * hl * a2 + sy * hw * b2 for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)))
    )
    return BagDimensions(
        length_mm=float(length),
        width_mm=float(width),
        height_mm=top_m * 1000.0,
        volume_l=volume_l,
        yaw_deg=float(yaw),
        centre_xy_m=(float(mid[0]), float(mid[1])),
        corners_xy_m=corners,
        extensions_mm=(exts[0], exts[1], exts[2], exts[3]),
    )
