"""Where each of the bag's four sides is, and what that rests on.

A side is found from the points of its core strip (the middle of the side, away from the corners),
as outward positions ``a`` against heights ``h``:

- **Seen face.**  Points below the top's rim and outside it, in height bands: each band's median is the
  side's profile at that height; where the data reach the lower part of the side (or turn back in below
  the widest band) the bag's bulge was seen, and the outermost band is the side.  Points inside the
  top's rim at those heights belong to the far side and never count here.
- **Free space.**  An unseen side lies beyond the last surface seen on it (the top's rim, or the
  shoulder where its data stopped) and inside the bound the belt seen beyond it sets: a camera that saw
  the belt past the bag saw no bag along that ray (`free_space_bound_m`).
- **Model.**  The shoulder seen, continued to vertical (`shoulder_extension_m`), says how far past the
  last seen surface the side goes; the free-space bound clips it.  When the bound is tighter than the
  model is sure, the side is pinned by free space; otherwise it rests on the model.

Each estimate carries a 1-σ uncertainty from the geometry: the band medians' scatter over their
point counts, the point spacing, the model's extrapolation, and the width of the free-space interval.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from edge.results import Evidence
from edge.vision.stats import median, percentile, percentiles

BagShapeKind = Literal["soft", "rigid"]

BAND_REL = 0.075  # height bands of the side profile, as a fraction of the bag's height
BAND_STARTS = np.arange(0.05, 0.95 - 1e-9, BAND_REL)
TOP_REL = 0.9  # points above this fraction of the height are the top
# A side whose dense data reach this low (fraction of the height) was seen at and below its bulge.
SEEN_BELOW_REL = 0.3
# The bulge of a soft bag is at 30-50 % of its height: data down to here that turn back in below the
# outermost band also saw it.
BULGE_MAX_REL = 0.5
BULGE_REL = 0.4  # the height the free-space bound is taken at
# Systematic floors on the uncertainty (m): what band statistics and point counts do not see, calibrated
# on simulated scenes (docs/benchmarks.md, "Uncertainty").
SEEN_FLOOR_M = 0.00075
# Depth noise is partly correlated over neighbouring pixels (a D4xx's errors come in patches), so a band
# of a few dozen points keeps about this fraction of one point's noise, however many points it has.
CORRELATED_NOISE_FRACTION = 0.4
# A face band must have points on both outer thirds of the strip (beyond ±SPAN_HALF), SPAN_SHARE each.
SPAN_HALF = 1.0 / 3.0
SPAN_SHARE = 0.15
STATS_SAMPLE = 2000  # band statistics on at most about this many points
MODEL_FRACTION = 0.5  # the shoulder model's extrapolation is known to half its length
MODEL_FLOOR_M = 0.0015


@dataclass(frozen=True)
class SideEstimate:
    """One side: its outward position from the footprint centre, and what it rests on."""

    position_m: float
    evidence: Evidence
    sigma_m: float
    last_seen_m: float  # the outermost surface seen on this side
    bound_m: float | None  # the free-space bound, when a camera saw belt beyond the side
    extension_m: float  # what the shoulder model adds past the last surface seen
    lowest_rel: float  # the lowest dense face band seen (1.0: no face band)
    # The part of `sigma_m` that comes from the bag's shape (the soft-bag fraction): opposite sides of
    # one bag share its shape, so for a dimension these parts add rather than combine in quadrature.
    shape_sigma_m: float = 0.0


@dataclass(frozen=True)
class FaceBand:
    lo_rel: float
    median_m: float
    sigma_m: float  # of the median
    count: int
    spans: bool = True  # its points cover the strip, not only one end of it


def _robust_spread(x: NDArray[np.floating], mid: Any = None) -> float:
    """1.4826 × the median absolute deviation of ``x`` (about ``mid``, its median, when given)."""
    if x.size <= 1:
        return 0.0
    return float(1.4826 * median(np.abs(x - (median(x) if mid is None else mid))))


def top_rim_m(
    a: NDArray[np.floating], h: NDArray[np.floating], top_m: float, noise_m: float = 0.0
) -> float | None:
    """How far out the top reaches on this side, or None when too little of the top is seen.

    The top's points are those within 10 % of its height, or 2 σ of the noise where that is more: a
    noisy top point near the rim must not fall out of the top and pull the rim in.  Their 99th
    percentile sits a hundredth of the top's span inside its rim (points spread evenly over a flat
    top), so that hundredth is added back: a robust edge, not the one outlying point."""
    top = a[h >= top_m - max((1.0 - TOP_REL) * top_m, 2.0 * noise_m)]
    if top.size < 10:
        return None
    p50, p99 = percentiles(top, [50.0, 99.0])
    return float(p99 + (p99 - p50) * (0.01 / 0.49))


def face_bands(
    a: NDArray[np.floating],
    h: NDArray[np.floating],
    sigma_a: NDArray[np.float64],
    sigma_h: NDArray[np.float64],
    top_m: float,
    inner_m: float,
    across: NDArray[np.float64] | None = None,
) -> list[FaceBand]:
    """The side's profile: per height band, the median position of the points outside ``inner_m``.

    Only bands clearly below the top count: within 2.5 σ of the top's height a noisy point of the top
    near its rim is as likely as a point of the face.  A band counts when it holds at least 4 points and
    a tenth of the fullest band's, so a few stray grazing points do not make a face."""
    noise_h = float(median(sigma_h[:: sigma_h.size // STATS_SAMPLE + 1])) if sigma_h.size else 0.0
    face_top = min(TOP_REL, 1.0 - 2.5 * noise_h / top_m) if top_m > 0 else TOP_REL
    n_bands = int(np.sum(face_top + 1e-9 >= BAND_STARTS + BAND_REL))
    rel = h / top_m
    sel = (a > inner_m) & (rel >= BAND_STARTS[0]) & (rel < BAND_STARTS[0] + n_bands * BAND_REL)
    band = np.floor((rel[sel] - BAND_STARTS[0]) / BAND_REL).astype(np.int16)  # < n_bands: radix-sorted
    # Grouped by band, each band's points in their own order (a stable sort): one slice per band.
    order = np.flatnonzero(sel)[np.argsort(band, kind="stable")]
    a_s, s_s = a[order], sigma_a[order]
    across_s = across[order] if across is not None else None
    edges = np.searchsorted(np.sort(band), np.arange(n_bands + 1))
    raw: list[tuple[float, NDArray[np.floating], NDArray[np.floating], bool]] = []
    for k in range(n_bands):
        part = slice(int(edges[k]), int(edges[k + 1]))
        spans = True
        if across_s is not None and part.stop > part.start:
            n_part = part.stop - part.start  # shares by count: the same value as np.mean of the bools
            left = int(np.count_nonzero(across_s[part] < -SPAN_HALF)) / n_part
            right = int(np.count_nonzero(across_s[part] > SPAN_HALF)) / n_part
            spans = min(left, right) >= SPAN_SHARE
        raw.append((float(BAND_STARTS[k]), a_s[part], s_s[part], spans))
    fullest = max((x.size for _, x, _, _ in raw), default=0)
    need = max(4, math.ceil(0.1 * fullest))
    bands = []
    for lo, x, s, spans in raw:
        if x.size < need:
            continue
        # Statistics on a regular subsample of a dense band: its median is as good to far below its noise.
        xs, ss = x[:: x.size // STATS_SAMPLE + 1], s[:: s.size // STATS_SAMPLE + 1]
        noise = float(median(ss))
        mid = median(xs)
        spread = max(_robust_spread(xs, mid), noise)
        # White noise averages over the band's points; the spatially correlated part does not.
        sigma = math.hypot(spread / math.sqrt(x.size), CORRELATED_NOISE_FRACTION * noise)
        bands.append(FaceBand(lo, float(mid), sigma, int(x.size), spans))
    return bands


def face_was_seen(bands: list[FaceBand]) -> bool:
    """The data reach the lower part of the side, or reach the bulge and turn back in below the
    outermost band: either way the side's widest point was seen."""
    if not bands:
        return False
    lowest = min(b.lo_rel for b in bands)
    if lowest <= SEEN_BELOW_REL:
        return True
    outer = max(bands, key=lambda b: b.median_m)
    return lowest <= BULGE_MAX_REL and outer.lo_rel >= lowest + 2 * BAND_REL


def _fit_circle(u: NDArray[np.float64], z: NDArray[np.float64]) -> tuple[float, float, float] | None:
    """Least-squares (Kåsa) circle through profile points: centre u, centre z, radius."""
    m = np.stack([u, z, np.ones_like(u)], axis=1)
    b = u**2 + z**2
    sol, *_ = np.linalg.lstsq(m, b, rcond=None)
    cu, cz = sol[0] / 2.0, sol[1] / 2.0
    r2 = sol[2] + cu**2 + cz**2
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return float(cu), float(cz), float(math.sqrt(r2))


def shoulder_extension_m(
    a: NDArray[np.floating], h: NDArray[np.floating], top_m: float, edge_m: float
) -> float:
    """How far past ``edge_m`` the side goes if the shoulder seen continues along its curvature to
    vertical (a circle fitted to the top profile where it falls away); 0 when no shoulder is seen (a
    box's sharp edge, or a top seen flat to its end)."""
    if a.size < 50 or top_m <= 0:
        return 0.0
    start = edge_m - 0.5 * top_m
    sel = a > start
    if int(sel.sum()) < 30:
        return 0.0
    step = 0.002
    bins = np.floor((a[sel] - start) / step).astype(np.int64)
    hv = h[sel]
    us, zs = [], []
    for b in np.unique(bins):
        m = bins == b
        if int(m.sum()) >= 4:
            us.append(start + (b + 0.5) * step)
            zs.append(float(percentile(hv[m], 90.0)))
    if len(us) < 6:
        return 0.0
    u, z = np.asarray(us), np.asarray(zs)
    slope = np.gradient(z, u)
    sh = (z < 0.97 * top_m) & (slope < -0.25)
    if int(sh.sum()) < 4:
        return 0.0
    fit = _fit_circle(u[sh], z[sh])
    if fit is None:
        return 0.0
    cu, _, r = fit
    r = min(r, 0.6 * top_m)
    return float(np.clip((cu + r) - edge_m, 0.0, 0.2 * r))


#: Where a soft bag's unseen side lies between its last surface seen (fraction 0) and the free-space
#: bound (1), and how sure that is (1 σ, as a fraction of the interval), by how squarely the best
#: camera faced the side (incidence at the bulge) and how low on the side its data reached.  A side
#: some camera faced whose data still stop above the bulge has little beyond its last surface; a side
#: every camera sees grazing (the ends along the rail axis) is lost on its shoulder, its bulge near the
#: bound; where nothing says which (a faced side hidden high up, by a neighbour or a hole), the interval's
#: middle, uniformly unsure.  Medians and spreads of where the truth lay in each cell, on the
#: simulator's bags of a training seed set (not the bench's; docs/benchmarks.md, "Uncertainty").
#: Rows: (incidence up to deg, lowest band up to, fraction, sigma); the first row that fits applies.
SOFT_FRACTION_TABLE: tuple[tuple[float, float, float, float], ...] = (
    (65.0, 0.46, 0.11, 0.15),
    (65.0, 0.60, 0.18, 0.14),
    (65.0, 1.01, 0.50, 0.29),
    (75.0, 0.46, 0.08, 0.14),
    (75.0, 0.60, 0.14, 0.11),
    (75.0, 1.01, 0.50, 0.29),
    (181.0, 0.46, 0.37, 0.15),
    (181.0, 0.60, 0.43, 0.16),
    (181.0, 1.01, 0.62, 0.12),
)
SOFT_UNBOUNDED_M = 0.010  # a soft side neither seen nor bounded could bulge this much further (1 σ)


def soft_fraction(lowest_rel: float, incidence_deg: float) -> tuple[float, float]:
    """(fraction, its 1 σ) of the [last seen, free-space bound] interval where a soft bag's unseen
    side is expected (`SOFT_FRACTION_TABLE`)."""
    for max_inc, max_low, frac, sigma in SOFT_FRACTION_TABLE:
        if incidence_deg <= max_inc and lowest_rel <= max_low:
            return frac, sigma
    return 0.5, 0.29


def estimate_side(
    a: NDArray[np.floating],
    h: NDArray[np.floating],
    sigma_a: NDArray[np.float64],
    sigma_h: NDArray[np.float64],
    top_m: float,
    spacing_m: float,
    bound_m: float | None,
    shape: BagShapeKind = "soft",
    use_model: bool = True,
    incidence_deg: float = 90.0,
    across: NDArray[np.float64] | None = None,
) -> SideEstimate:
    """One side from its core-strip points: outward position ``a``, height ``h``, and each point's depth
    noise along ``a`` and along the vertical (its range noise, along its ray, projected).

    ``shape`` says what an unseen side is like: ``soft`` (a grain bag, bulging past its top's rim) or
    ``rigid`` (a box: vertical sides, so its top's rim is its footprint); ``incidence_deg`` is how
    squarely the best camera faced the side's bulge (`best_incidence_deg`)."""
    # The strip's typical noise, on a regular subsample as the bands' (it varies smoothly with range).
    noise = float(median(sigma_a[:: sigma_a.size // STATS_SAMPLE + 1])) if sigma_a.size else 0.0
    noise_h = float(median(sigma_h[:: sigma_h.size // STATS_SAMPLE + 1])) if sigma_h.size else 0.0
    rim = top_rim_m(a, h, top_m, noise_h)
    if rim is None:
        rim = float(percentile(a, 99.5)) if a.size else 0.0
    # A face hangs at or outside the top's rim; points further in at face heights are the far side's.
    inner = rim - max(0.005, 3.0 * noise, spacing_m)
    bands = face_bands(a, h, sigma_a, sigma_h, top_m, inner, across)
    lowest = min((b.lo_rel for b in bands), default=1.0)
    spanning = [b for b in bands if b.spans]
    if face_was_seen(spanning):
        outer = max(spanning, key=lambda b: b.median_m)
        sigma = math.hypot(outer.sigma_m, SEEN_FLOOR_M)
        return SideEstimate(outer.median_m, Evidence.SEEN_FACE, sigma, outer.median_m, bound_m, 0.0, lowest)
    # Not seen: beyond the last surface seen.  A sampled surface ends on average half a point spacing
    # inside its true edge.
    last = max([rim + 0.5 * spacing_m] + [b.median_m for b in bands])
    edge_sigma = math.hypot(spacing_m / math.sqrt(12.0), SEEN_FLOOR_M)
    upper = None if bound_m is None else max(bound_m, last)
    if shape == "rigid":
        # A box's top is its footprint: the side is at the rim (and never past the belt seen beyond).
        position = last if upper is None else min(last, upper)
        return SideEstimate(
            position, Evidence.MODEL, math.hypot(edge_sigma, MODEL_FLOOR_M), last, bound_m, 0.0, lowest
        )
    if upper is not None:
        width = upper - last
        frac, frac_sigma = soft_fraction(lowest, incidence_deg)
        position = last + frac * width
        shape_sigma = frac_sigma * width
        # Both ends of the interval are read off noisy points: the last surface (a band or the rim)
        # and the belt beyond (the bound); their correlated noise does not average away.
        ends_sigma = CORRELATED_NOISE_FRACTION * noise
        sigma = math.sqrt(
            shape_sigma**2 + edge_sigma**2 + ((1.0 - frac) * ends_sigma) ** 2 + (frac * ends_sigma) ** 2
        )
        return SideEstimate(position, Evidence.FREE_SPACE, sigma, last, bound_m, 0.0, lowest, shape_sigma)
    # No belt seen beyond: only the shoulder seen, continued to vertical, says where the side is.
    ext = shoulder_extension_m(a, h, top_m, last) if use_model else 0.0
    shape_sigma = math.hypot(MODEL_FRACTION * ext, SOFT_UNBOUNDED_M)
    sigma = math.hypot(shape_sigma, edge_sigma)
    return SideEstimate(last + ext, Evidence.MODEL, sigma, last, bound_m, ext, lowest, shape_sigma)


def dimension_sigma_m(a: SideEstimate, b: SideEstimate) -> float:
    """1-σ of the distance between two opposite sides: their own errors in quadrature, the parts that
    come from the bag's shape added (one bag, one shape)."""
    own_a = math.sqrt(max(a.sigma_m**2 - a.shape_sigma_m**2, 0.0))
    own_b = math.sqrt(max(b.sigma_m**2 - b.shape_sigma_m**2, 0.0))
    return math.sqrt(own_a**2 + own_b**2 + (a.shape_sigma_m + b.shape_sigma_m) ** 2)


def best_incidence_deg(
    cameras_m: NDArray[np.float64], point_m: NDArray[np.float64], normal: NDArray[np.float64]
) -> float:
    """The smallest angle between a side's outward normal at ``point_m`` and the direction to any of
    the cameras (0: faced square on, 90: grazing, over 90: facing away)."""
    best = -1.0
    for cam in cameras_m:
        v = cam - point_m
        best = max(best, float(normal @ v) / max(float(np.linalg.norm(v)), 1e-9))
    return math.degrees(math.acos(float(np.clip(best, -1.0, 1.0))))
