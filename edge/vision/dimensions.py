"""Dimensions from the bag's points: L and W from a minimum-area rectangle, H above the belt, volume.

The footprint rectangle gives the bag's axes (yaw-invariant, unlike the paper's axis-aligned bounds);
each of its four sides is then placed from the evidence on that side (`edge.vision.sides`: a face seen,
free space, or the shoulder model) and the height from the top surface, averaged until the depth noise
is below a third of a millimetre.  Every dimension carries what it rests on and a 1-σ uncertainty.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.results import DimensionQuality, Evidence, Quality
from edge.vision.rows import rows
from edge.vision.segment import Grid, height_map
from edge.vision.sides import (
    BULGE_REL,
    BagShapeKind,
    SideEstimate,
    best_incidence_deg,
    dimension_sigma_m,
    estimate_side,
)
from edge.vision.stats import median, percentile, percentiles


@dataclass(frozen=True)
class BagDimensions:
    length_mm: float
    width_mm: float
    height_mm: float
    volume_l: float
    yaw_deg: float  # direction of the length axis from world X, in (-90, 90]
    centre_xy_m: tuple[float, float]
    corners_xy_m: tuple[tuple[float, float], ...]  # the fitted footprint rectangle
    extensions_mm: tuple[float, float, float, float]  # past the last surface seen, at -L, +L, -W, +W ends
    quality: Quality | None = None  # evidence and 1-σ uncertainty per dimension
    sides: tuple[SideEstimate, ...] = ()  # -L, +L, -W, +W


def _axis_frame(footprint_xy: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Centre and angle (rad) of the minimum-area rectangle of the footprint cells."""
    (cx, cy), (w, h), ang = cv2.minAreaRect(footprint_xy.astype(np.float32))
    theta = math.radians(ang)
    if h > w:
        theta += math.pi / 2
    return np.array([cx, cy]), theta


@dataclass(frozen=True)
class FreeSpace:
    """Belt points one view saw, and where its two imagers were: their rays cannot pass through the bag."""

    belt_xy_m: NDArray[np.floating]
    imagers_m: NDArray[np.float64]  # 2×3: left (depth origin) and right imager centres, world frame
    belt_sigma_m: float = 0.0  # depth noise where this view sees the belt
    belt_h_m: NDArray[np.float64] | None = None  # the belt points' heights above the fitted plane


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
    that segment sits at u_P + (u_C − u_P)·z_b/z_C, which bounds the bag's outermost point.  The bound
    is the innermost of these (a low percentile); each is first moved out by twice the depth noise
    along the axis (a point's depth error moves it along its ray), or the innermost would be the one
    whose noise happened to pull it in furthest, and the bound would cut into the bag at long range.
    """
    placed = []
    for fs in free:
        bx, by = fs.belt_xy_m[:, 0], fs.belt_xy_m[:, 1]
        # Each belt point's place along the axis and across it (no float64 N×2 copy, as `@` makes).
        u_all, p_across = bx * axis[0] + by * axis[1] - float(centre @ axis), bx * across[0] + by * across[1]
        placed.append((fs.imagers_m, fs.belt_sigma_m, u_all, p_across))
    return _bound_m(placed, float(centre @ across), centre, axis, across, edge_m, half_band_m, bulge_m)


#: One view's imagers and belt noise (`FreeSpace`), and its belt points' places along the side's axis
#: and across it.
_Placed = tuple[NDArray[np.float64], float, NDArray[np.floating], NDArray[np.floating]]


def _bound_m(
    placed: Sequence[_Placed],
    across_at_m: float,
    centre: NDArray[np.float64],
    axis: NDArray[np.float64],
    across: NDArray[np.float64],
    edge_m: float,
    half_band_m: float,
    bulge_m: float,
) -> float | None:
    """`free_space_bound_m` from each view's belt points already placed: along ``axis`` from ``centre``,
    and along ``across`` from any origin at which ``centre`` sits at ``across_at_m``."""
    bounds: list[NDArray[np.float64]] = []
    for imagers, belt_sigma_m, u_all, p_across in placed:
        beyond = (u_all > edge_m) & (u_all < edge_m + 0.15)
        if int(np.count_nonzero(beyond)) < 10:
            continue
        # Each imager's ray to a point is in the side's band at the bulge height only for points in a
        # window across the axis; the rest are never counted, so only the window's are placed.
        cams = [(bulge_m / float(cam[2]), cam[:2] - centre) for cam in imagers]
        window = _band_window(cams, across, half_band_m)
        if window is not None:
            lo, hi = window
            beyond &= (p_across > lo + across_at_m) & (p_across < hi + across_at_m)
        u, v = u_all[beyond], p_across[beyond] - across_at_m
        # Each point's ray from the depth imager: its share along the axis.
        origin = imagers[0]
        o_rel = origin[:2] - centre
        du, dv = u - float(o_rel @ axis), v - float(o_rel @ across)
        along = np.abs(du) / np.maximum(np.sqrt(du * du + dv * dv + origin[2] * origin[2]), 1e-9)
        noise_out = 2.0 * belt_sigma_m * along
        for f, c_rel in cams:
            uq = u + noise_out + (float(c_rel @ axis) - u) * f
            vq = v + (float(c_rel @ across) - v) * f
            ok = np.abs(vq) < half_band_m
            if int(np.count_nonzero(ok)) >= 5:
                bounds.append(uq[ok])
    if not bounds:
        return None
    return float(percentile(np.concatenate(bounds), 1.0))


#: How far the window `_band_window` gives is widened on each side (m): far beyond any rounding of the
#: band test, so that no point the test would take is left out of the window.
BAND_WINDOW_MARGIN_M = 1e-6


def _band_window(
    cams: list[tuple[float, NDArray[np.float64]]], across: NDArray[np.float64], half_band_m: float
) -> tuple[float, float] | None:
    """The points across the axis (v, from the side's centre) whose ray to any of the imagers can be in
    the side's band at the bulge height: |v + (v_C − v)·f| < half band is v·(1 − f) within the band
    less v_C·f, so v lies between the bounds this gives (widened by `BAND_WINDOW_MARGIN_M`).  None when
    an imager is at or below the bulge height (f ≥ 1: no window)."""
    lo, hi = math.inf, -math.inf
    for f, c_rel in cams:
        if not f < 1.0:
            return None
        c_v = float(c_rel @ across)
        lo = min(lo, (-half_band_m - c_v * f) / (1.0 - f))
        hi = max(hi, (half_band_m - c_v * f) / (1.0 - f))
    return lo - BAND_WINDOW_MARGIN_M, hi + BAND_WINDOW_MARGIN_M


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


HEIGHT_NOISE_TARGET_M = 0.0003  # average the top until its noise is this small (or the window is full)
HEIGHT_FLOOR_M = 0.0006  # what the top's statistics do not see (shape, quantile): calibrated on the simulator
HEIGHT_CORRELATED = 0.15  # of one point's vertical noise, left after averaging the top's patches
HEIGHT_QUANTILE = 98.0
TOP_FIT_QUANTILE = 90.0  # of the fitted top over its points
CORE_STRIP = 0.3  # half-width of a side's core strip, as a fraction of the side's length
TOP_FRACTION = 0.8  # cells this high (of a first estimate) are the top
# Empty cells kept around the bag's height map: beyond the reach of its 7 × 7 filters (a closing's
# dilation and erosion, and the blurs), so that they see what they would on the whole station.
HEIGHT_MAP_MARGIN_CELLS = 8


@dataclass(frozen=True)
class TopHeight:
    height_m: float
    sigma_m: float
    points: int  # the top's points the fit rests on


def _surface_terms(x: NDArray[np.float64], y: NDArray[np.float64], quadratic: bool) -> NDArray[np.float64]:
    cols = [np.ones_like(x), x, y] + ([x * x, x * y, y * y] if quadratic else [])
    return np.stack(cols, axis=1)


TOP_FIT_MAX_POINTS = 8_000  # a regular subsample beyond this: plenty for six coefficients
NORMAL_EQUATIONS_MAX_COND = 1e10  # beyond this the normal equations lose digits: lstsq's SVD instead


def _least_squares(a: NDArray[np.floating], b: NDArray[np.floating]) -> NDArray[np.floating]:
    """``np.linalg.lstsq(a, b)``'s solution for a tall ``a`` of a few well-scaled columns (the top's
    surface terms, in centred metres), through the normal equations in float64: a fifth of the SVD's
    time, and the same fit to ~1e-15 m on the top (cond(aᵀa) ~ 1e4).  Returned in the inputs' type,
    as lstsq returns it; an ill-conditioned ``a`` goes to lstsq itself."""
    a64 = a.astype(np.float64, copy=False)
    ata = a64.T @ a64
    if np.linalg.cond(ata) < NORMAL_EQUATIONS_MAX_COND:
        coef = np.linalg.solve(ata, a64.T @ b.astype(np.float64, copy=False))
    else:
        coef = np.linalg.lstsq(a, b, rcond=None)[0]
    return coef.astype(np.result_type(a, b), copy=False)


def top_height(
    xy: NDArray[np.floating],
    h: NDArray[np.floating],
    sigma_pt: NDArray[np.float64],
    hmap: NDArray[np.float64],
    shape: BagShapeKind = "soft",
) -> TopHeight:
    """The bag's height: the highest part of a smooth surface fitted to its top.

    A high quantile of the raw heights is a quantile of the noise as much as of the top (at 1.2 m a
    D435i reads ~5 mm a point, a stereo camera at 1.5 m more than 1 cm), so it reads high by about
    twice the noise.  A surface fitted to every point of the top averages that away.  A soft bag's top
    is a quadratic (a dome or a sag; its height is the 90th percentile of the fit over the top's
    points); a rigid box's is a plane parallel to the belt, and any tilt the camera shows in it is the
    camera's distortion, so its height is the plane's middle.  ``xy`` holds the points' x, y in its
    first two columns (any further columns are not read); ``hmap`` is the bag's height map (a first
    estimate to start from).  The uncertainty is the fit's standard error."""
    quadratic = shape == "soft"
    quantile = TOP_FIT_QUANTILE if quadratic else 50.0
    filled = np.isfinite(hmap)
    hm = np.nan_to_num(hmap, nan=0.0).astype(np.float32)
    f = filled.astype(np.float32)
    smooth = cv2.blur(hm, (7, 7)) / np.maximum(cv2.blur(f, (7, 7)), 1e-6)
    h0 = float(percentile(smooth[filled], HEIGHT_QUANTILE))
    upper = h > 0.5 * h0
    sigma_p = float(median(sigma_pt[upper])) if upper.any() else float(median(sigma_pt))
    # The top's candidates: within a fifth of the height of it, or 4 σ where the noise is larger (a cut
    # into the noise would keep only its upper half and read the top high).
    cand = h > h0 - max((1.0 - TOP_FRACTION) * h0, 4.0 * sigma_p)
    if int(cand.sum()) < 12:
        return TopHeight(h0, math.hypot(sigma_p, HEIGHT_FLOOR_M), 0)
    step = int(cand.sum()) // TOP_FIT_MAX_POINTS + 1
    cxy, ch = rows(xy, cand)[::step, :2], h[cand][::step]
    c = np.array([cxy[:, 0].mean(), cxy[:, 1].mean()])
    terms = _surface_terms(cxy[:, 0] - c[0], cxy[:, 1] - c[1], quadratic)
    # Start from points near the top's level (its upper quartile: unbiased by noise, which the first
    # estimate h0, a quantile of few-point windows, is not), cut wide enough not to truncate the noise.
    fit_h = float(percentile(ch, 75.0))
    sel = ch > fit_h - max(3.5 * sigma_p, 0.003)
    rms = sigma_p
    for _ in range(3):
        if int(sel.sum()) < 12:
            return TopHeight(h0, math.hypot(sigma_p, HEIGHT_FLOOR_M), 0)
        coef = _least_squares(rows(terms, sel), ch[sel])
        full = terms @ coef
        rms = float(np.sqrt(np.mean((ch[sel] - full[sel]) ** 2)))
        fit_h = float(percentile(full[sel], quantile))
        # Points of the top: within 3 noise of the fitted surface, and where that surface is near its top.
        sel = (np.abs(ch - full) < max(3.0 * max(rms, sigma_p), 0.002)) & (
            full > fit_h - max(0.004, 0.05 * fit_h)
        )
    n = int(sel.sum()) * step
    # Standard error of the fit's top: the residual noise over the points it rests on; the depth noise's
    # spatially correlated part averages only over the patches the top spans, not over its points.
    se = rms / math.sqrt(max(n / terms.shape[1], 1.0))
    return TopHeight(fit_h, math.sqrt(se**2 + HEIGHT_FLOOR_M**2 + (HEIGHT_CORRELATED * sigma_p) ** 2), n)


def belt_offset_m(
    belt_xy: NDArray[np.floating] | None,
    belt_h: NDArray[np.floating] | None,
    centre: NDArray[np.float64],
    ax: NDArray[np.float64],
    ay: NDArray[np.float64],
    half_extents: tuple[float, float],
) -> tuple[float, float]:
    """Where the belt really is around the bag, against the fitted plane: (offset, its 1-σ), metres.

    The belt in a ring 2-15 cm outside the footprint: a floor that is not one plane (a stereo floor
    sags by centimetres far out) sits higher or lower under the bag than the plane fitted over the
    whole station.  Half the offset counts as uncertainty: the floor under the bag is not seen."""
    if belt_xy is None or belt_h is None:
        return 0.0, 0.0
    rel = belt_xy - centre
    return _ring_offset(rel @ ax, rel @ ay, belt_h, half_extents)


def _ring_offset(
    pu: NDArray[np.floating],
    pv: NDArray[np.floating],
    belt_h: NDArray[np.floating],
    half: tuple[float, float],
) -> tuple[float, float]:
    """`belt_offset_m` from the belt points' places along the footprint's axes, from its centre."""
    if belt_h.shape[0] < 20:
        return 0.0, 0.0
    outside = np.maximum(np.abs(pu) - half[0], np.abs(pv) - half[1])
    ring = (outside > 0.02) & (outside < 0.15)
    if int(np.count_nonzero(ring)) < 20:
        return 0.0, 0.0
    hr = belt_h[ring]
    offset = float(median(hr))
    spread = float(1.4826 * median(np.abs(hr - offset)))
    return offset, math.hypot(spread / math.sqrt(hr.size), 0.5 * offset)


def _weaker(a: Evidence, b: Evidence) -> Evidence:
    return a if a.value >= b.value else b


@dataclass(frozen=True)
class _Footprint:
    """The footprint rectangle's frame, and every point's place in it."""

    centre: NDArray[np.float64]
    theta: float  # angle of the u axis from world X, rad
    ax: NDArray[np.float64]  # u axis (unit, xy)
    ay: NDArray[np.float64]  # v axis
    pu: NDArray[np.float64]  # each point along u, m from the centre
    pv: NDArray[np.float64]
    q_u: NDArray[np.float64]  # 1st and 99th percentiles of pu
    q_v: NDArray[np.float64]


def _footprint(bag_xyz: NDArray[np.floating], grid: Grid, hmap: NDArray[np.float64]) -> _Footprint:
    rr, cc = np.nonzero(_hull_candidates(np.isfinite(hmap)))
    centre, theta = _axis_frame(grid.centres(rr, cc))
    ax = np.array([math.cos(theta), math.sin(theta)])
    ay = np.array([-math.sin(theta), math.cos(theta)])
    x, y = bag_xyz[:, 0] - centre[0], bag_xyz[:, 1] - centre[1]  # columns: no N×2 float64 copy
    pu, pv = x * ax[0] + y * ax[1], x * ay[0] + y * ay[1]
    return _Footprint(
        centre, theta, ax, ay, pu, pv, percentiles(pu, [1.0, 99.0]), percentiles(pv, [1.0, 99.0])
    )


@dataclass(frozen=True)
class _NearBelt:
    """One view's belt near the bag (`_near_free_space`) in the footprint's frame: each point's place
    along its u and v axes (m from its centre), with the view's imagers, noise and the points' heights
    (`FreeSpace`): what the sides' bounds and the belt's offset read."""

    imagers_m: NDArray[np.float64]
    belt_sigma_m: float
    pu: NDArray[np.float64]
    pv: NDArray[np.float64]
    belt_h_m: NDArray[np.float64] | None


def _hull_candidates(filled: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The filled cells that can lie on the boundary of the filled cells' convex hull: each row's
    first and last, each column's top and bottom.  A cell on the hull's boundary is outermost in its
    row (on an edge that is not along the rows) or in its column, so every one of them is here, and
    the hull, and the minimum-area rectangle on it, are those of all the cells; a sparse footprint's
    holes make thousands of rim cells, where this is a few hundred."""
    h, w = filled.shape
    out = np.zeros_like(filled)
    r, c = np.flatnonzero(filled.any(axis=1)), np.flatnonzero(filled.any(axis=0))
    out[r, np.argmax(filled[r], axis=1)] = True
    out[r, w - 1 - np.argmax(filled[r, ::-1], axis=1)] = True
    out[np.argmax(filled[:, c], axis=0), c] = True
    out[h - 1 - np.argmax(filled[::-1, c], axis=0), c] = True
    return out


def _near_free_space(free: list[FreeSpace], fp: _Footprint) -> list[_NearBelt]:
    """Each view's belt cropped to what the sides' bounds can reach (20 cm past the footprint)."""
    reach_u = max(abs(fp.q_u[0]), abs(fp.q_u[1])) + 0.2
    reach_v = max(abs(fp.q_v[0]), abs(fp.q_v[1])) + 0.2
    cropped = []
    for fs in free:
        x, y = fs.belt_xy_m[:, 0] - fp.centre[0], fs.belt_xy_m[:, 1] - fp.centre[1]  # columns: no N×2 copy
        pu, pv = x * fp.ax[0] + y * fp.ax[1], x * fp.ay[0] + y * fp.ay[1]
        near = np.flatnonzero((np.abs(pu) < reach_u) & (np.abs(pv) < reach_v))
        h_near = fs.belt_h_m[near] if fs.belt_h_m is not None else None
        cropped.append(_NearBelt(fs.imagers_m, fs.belt_sigma_m, pu[near], pv[near], h_near))
    return cropped


@dataclass(frozen=True)
class _PointNoise:
    """Each point's 1-σ depth noise along the footprint's u and v axes (the noise lies along its ray)."""

    along_u: NDArray[np.float64]
    along_v: NDArray[np.float64]


@dataclass(frozen=True)
class _Strip:
    """One side's core strip: the points' positions along the side's outward axis, which of them are
    in the strip and where across it (-1..1), the axis and the one across it, the percentiles across,
    the points' noise along the axis; and which footprint axis is the side's (0: u, 1: v) and whether
    it points out along it (+1) or against it (-1)."""

    along: NDArray[np.float64]
    core: NDArray[np.bool_]
    across: NDArray[np.float64]
    d_axis: NDArray[np.float64]
    d_across: NDArray[np.float64]
    q: NDArray[np.float64]
    noise_axis: NDArray[np.float64]
    footprint_axis: int
    sign: float


def _strips(fp: _Footprint, noise: _PointNoise) -> tuple[_Strip, ...]:
    """The four sides' core strips (-u, +u, -v, +v): the middle 60 % of each side, away from the
    rounded corners."""
    across_v = (fp.pv - fp.q_v.mean()) / (CORE_STRIP * (fp.q_v[1] - fp.q_v[0]))
    across_u = (fp.pu - fp.q_u.mean()) / (CORE_STRIP * (fp.q_u[1] - fp.q_u[0]))
    core_v = np.abs(across_v) < 1.0
    core_u = np.abs(across_u) < 1.0
    return (
        _Strip(-fp.pu, core_v, across_v, -fp.ax, fp.ay, fp.q_v, noise.along_u, 0, -1.0),
        _Strip(fp.pu, core_v, across_v, fp.ax, fp.ay, fp.q_v, noise.along_u, 0, 1.0),
        _Strip(-fp.pv, core_u, across_u, -fp.ay, fp.ax, fp.q_u, noise.along_v, 1, -1.0),
        _Strip(fp.pv, core_u, across_u, fp.ay, fp.ax, fp.q_u, noise.along_v, 1, 1.0),
    )


@dataclass(frozen=True)
class _SideContext:
    """What every side's estimate shares."""

    centre: NDArray[np.float64]
    bag_h: NDArray[np.floating]
    noise_h: NDArray[np.float64]
    top_m: float
    free: list[_NearBelt]
    cameras: NDArray[np.float64]
    spacing_m: float
    shape: BagShapeKind
    use_shoulder_model: bool


def _side_estimate(st: _Strip, ctx: _SideContext) -> SideEstimate:
    """One side placed from its strip's points and what the views saw past it (`estimate_side`)."""
    a, hh = st.along[st.core], ctx.bag_h[st.core]
    top_m = ctx.top_m
    c_side = ctx.centre + st.d_across * float(np.mean(st.q))
    bound = None
    if ctx.free:
        rim = float(percentile(a[hh >= 0.9 * top_m], 99.0)) if np.any(hh >= 0.9 * top_m) else float(a.max())
        bound = _side_bound_m(ctx.free, ctx.centre, st, rim, BULGE_REL * top_m)
    at = c_side + st.d_axis * float(percentile(a, 99.0))
    incidence = (
        best_incidence_deg(
            ctx.cameras, np.array([at[0], at[1], BULGE_REL * top_m]), np.array([*st.d_axis, 0.0])
        )
        if ctx.cameras.size
        else 90.0
    )
    return estimate_side(
        a, hh, st.noise_axis[st.core], ctx.noise_h[st.core], top_m, ctx.spacing_m, bound, ctx.shape,
        ctx.use_shoulder_model, incidence, st.across[st.core],
    )  # fmt: skip


def _side_bound_m(
    near: list[_NearBelt], centre: NDArray[np.float64], st: _Strip, rim_m: float, bulge_m: float
) -> float | None:
    """`free_space_bound_m` for one side of the footprint centred at ``centre``: its strip's axis from
    the side's centre (the footprint's, moved to the middle of the strip across), its band 12 % of the
    strip wide, its edge at ``rim_m``.  The belt points' places come from the projections
    `_near_free_space` made, not from their coordinates again."""
    shift = float(np.mean(st.q))  # the side's centre sits this far from the footprint's, across the axis
    k = st.footprint_axis
    placed = [
        (nb.imagers_m, nb.belt_sigma_m, st.sign * (nb.pu, nb.pv)[k], (nb.pu, nb.pv)[1 - k]) for nb in near
    ]
    c_side = centre + st.d_across * shift
    half_band = 0.12 * float(st.q[1] - st.q[0])
    return _bound_m(placed, shift, c_side, st.d_axis, st.d_across, rim_m, half_band, bulge_m)


def _belt_offset(near: list[_NearBelt], half: tuple[float, float]) -> tuple[float, float]:
    """The belt's level around the bag against the fitted plane, and its 1-σ (`belt_offset_m`)."""
    levelled = [nb for nb in near if nb.belt_h_m is not None]
    if not levelled:
        return 0.0, 0.0
    pu = np.concatenate([nb.pu for nb in levelled])
    pv = np.concatenate([nb.pv for nb in levelled])
    belt_h = np.concatenate([nb.belt_h_m for nb in levelled if nb.belt_h_m is not None])
    return _ring_offset(pu, pv, belt_h, half)


def _rectangle(
    mid: NDArray[np.float64], theta: float, length_mm: float, width_mm: float
) -> tuple[tuple[float, float], ...]:
    """The corners of a length × width rectangle at ``mid``, its length along ``theta``."""
    a2 = np.array([math.cos(theta), math.sin(theta)])
    b2 = np.array([-math.sin(theta), math.cos(theta)])
    hl, hw = length_mm / 2000.0, width_mm / 2000.0
    return tuple(
        (float(p[0]), float(p[1]))
        for p in (mid + sx * hl * a2 + sy * hw * b2 for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)))
    )


@dataclass(frozen=True)
class _Extents:
    """Length and width from the four sides (length the longer), the length axis, the sides in
    -L, +L, -W, +W order, each dimension's quality, the rectangle's middle and half-extents along u, v."""

    length_mm: float
    width_mm: float
    theta: float
    sides: list[SideEstimate]
    q_length: DimensionQuality
    q_width: DimensionQuality
    mid: NDArray[np.float64]
    half_m: tuple[float, float]


def _extents(fp: _Footprint, sides: list[SideEstimate]) -> _Extents:
    """The rectangle the four sides (-u, +u, -v, +v) make, turned so that its length is the longer side."""
    lo_u, hi_u = -sides[0].position_m, sides[1].position_m
    lo_v, hi_v = -sides[2].position_m, sides[3].position_m
    length = (hi_u - lo_u) * 1000.0
    width = (hi_v - lo_v) * 1000.0
    q_len = DimensionQuality(
        _weaker(sides[0].evidence, sides[1].evidence), dimension_sigma_m(sides[0], sides[1]) * 1000.0
    )
    q_wid = DimensionQuality(
        _weaker(sides[2].evidence, sides[3].evidence), dimension_sigma_m(sides[2], sides[3]) * 1000.0
    )
    mid = fp.centre + fp.ax * (0.5 * (lo_u + hi_u)) + fp.ay * (0.5 * (lo_v + hi_v))
    theta = fp.theta
    if width > length:  # the length is the longer side
        length, width = width, length
        theta += math.pi / 2
        q_len, q_wid = q_wid, q_len
        sides = [sides[2], sides[3], sides[0], sides[1]]
    return _Extents(length, width, theta, sides, q_len, q_wid, mid, ((hi_u - lo_u) / 2, (hi_v - lo_v) / 2))


def measure_dimensions(
    bag_xyz: NDArray[np.floating],
    bag_h: NDArray[np.floating],
    grid: Grid,
    use_shoulder_model: bool = True,
    free: list[FreeSpace] | None = None,
    *,
    sigma_pt: NDArray[np.float64] | None = None,
    rays: NDArray[np.float64] | None = None,
    spacing_m: float = 0.0,
    shape: BagShapeKind = "soft",
) -> BagDimensions:
    """L, W, H, volume and yaw of the isolated bag's points (world frame, heights above the belt).

    ``free`` is what each view saw of the belt (the free-space bounds, and the belt's level around the
    bag); ``sigma_pt`` is each point's depth noise (default 1 mm) and ``rays`` its unit viewing ray (the
    noise lies along it; default vertical); ``spacing_m`` the points' spacing on the bag."""
    if sigma_pt is None:
        sigma_pt = np.full(bag_h.shape, 0.001)
    if rays is None:
        rays = np.tile([0.0, 0.0, -1.0], (bag_h.shape[0], 1))
    sigma_h_all = sigma_pt * np.abs(rays[:, 2])
    grid = grid.window(bag_xyz[:, :2], HEIGHT_MAP_MARGIN_CELLS)  # the bag's cells, not the station's
    hmap, _ = height_map(bag_xyz[:, :2], bag_h, grid)
    fp = _footprint(bag_xyz, grid, hmap)
    top = top_height(bag_xyz, bag_h, sigma_h_all, hmap, shape)  # whole rows: `rows` selects them fast
    near = _near_free_space(free, fp) if free else []
    noise = _PointNoise(
        along_u=sigma_pt * np.abs(rays[:, 0] * fp.ax[0] + rays[:, 1] * fp.ax[1]),
        along_v=sigma_pt * np.abs(rays[:, 0] * fp.ay[0] + rays[:, 1] * fp.ay[1]),
    )
    ctx = _SideContext(
        fp.centre,
        bag_h,
        sigma_h_all,
        top.height_m,
        near,
        np.concatenate([nb.imagers_m for nb in near]) if near else np.zeros((0, 3)),
        spacing_m,
        shape,
        use_shoulder_model,
    )
    sides = [_side_estimate(st, ctx) for st in _strips(fp, noise)]
    ext = _extents(fp, sides)
    exts = [max(0.0, (s.position_m - s.last_seen_m) * 1000.0) for s in ext.sides]
    offset, offset_sigma = _belt_offset(near, ext.half_m)
    q_h = DimensionQuality(Evidence.SEEN_FACE, math.hypot(top.sigma_m, offset_sigma) * 1000.0)
    return BagDimensions(
        length_mm=float(ext.length_mm),
        width_mm=float(ext.width_mm),
        height_mm=(top.height_m - offset) * 1000.0,
        volume_l=height_map_volume_l(hmap - offset, grid.cell_m),
        yaw_deg=float((math.degrees(ext.theta) + 90.0) % 180.0 - 90.0),
        centre_xy_m=(float(ext.mid[0]), float(ext.mid[1])),
        corners_xy_m=_rectangle(ext.mid, ext.theta, ext.length_mm, ext.width_mm),
        extensions_mm=(exts[0], exts[1], exts[2], exts[3]),
        quality=Quality(ext.q_length, ext.q_width, q_h),
        sides=tuple(ext.sides),
    )
