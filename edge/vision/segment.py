"""Isolate the bag: what stands above the belt, split into objects on a height-map grid."""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.results import ReasonCode
from edge.vision.rows import rows as take_rows  # `rows` is the grid's row count in this module
from edge.vision.stats import median

SPANNING = 0.95  # an object spanning this much of the station along the belt is a guard or frame
STATION_RADIUS_M = 0.05  # an object covering a cell this close to the station centre is "at the station"
_K3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class Grid:
    """A square-cell grid over the station region of the belt, or a window of one (`window`)."""

    half_length_m: float
    half_width_m: float
    cell_m: float
    origin: tuple[int, int] = (0, 0)  # (row, column) of this grid's first cell in the station's grid
    size: tuple[int, int] | None = None  # a window's (rows, columns); None: the whole station

    @property
    def shape(self) -> tuple[int, int]:
        """(rows along Y, columns along X)."""
        if self.size is not None:
            return self.size
        return int(np.ceil(2 * self.half_width_m / self.cell_m)), int(
            np.ceil(2 * self.half_length_m / self.cell_m)
        )

    def cells(
        self, xy: NDArray[np.floating]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        """(row, col, inside) for each XY point."""
        col = _cell_index(xy[:, 0], self.half_length_m, self.cell_m, self.origin[1])
        row = _cell_index(xy[:, 1], self.half_width_m, self.cell_m, self.origin[0])
        rows, cols = self.shape
        # 0 <= i < n as one test: a negative index seen as unsigned is beyond any grid.
        inside = (col.view(np.uint64) < cols) & (row.view(np.uint64) < rows)
        return row, col, inside

    def centres(self, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> NDArray[np.float64]:
        r, c = rows + self.origin[0], cols + self.origin[1]
        return np.stack(
            [(c + 0.5) * self.cell_m - self.half_length_m, (r + 0.5) * self.cell_m - self.half_width_m],
            axis=1,
        )

    def window(self, xy: NDArray[np.floating], margin_cells: int) -> Grid:
        """The smallest window of this grid that holds every point of ``xy`` inside it, and
        ``margin_cells`` of empty cells around them (clipped to the grid).  Each point falls in the same
        cell of the station's grid as before, so per-cell statistics are unchanged; filters whose
        reach is within the margin see the same neighbourhoods."""
        row, col, inside = self.cells(xy)
        rows, cols = self.shape
        if not inside.any():
            return self
        r0, r1 = (
            max(int(row[inside].min()) - margin_cells, 0),
            min(int(row[inside].max()) + margin_cells + 1, rows),
        )
        c0, c1 = (
            max(int(col[inside].min()) - margin_cells, 0),
            min(int(col[inside].max()) + margin_cells + 1, cols),
        )
        return replace(self, origin=(self.origin[0] + r0, self.origin[1] + c0), size=(r1 - r0, c1 - c0))


def _cell_index(x: NDArray[np.floating], half_m: float, cell_m: float, origin: int) -> NDArray[np.int64]:
    """``floor((x + half_m) / cell_m) - origin`` as integers, in ``x``'s precision as that expression
    computes it, with one temporary rewritten in place rather than one array per step (on the
    station's ~250 k fused points, with the one-test bounds in `Grid.cells`: 1.4 -> 0.8 ms)."""
    t = x + half_m
    if t.dtype.kind != "f":
        return np.floor(t / cell_m).astype(np.int64) - origin
    np.divide(t, cell_m, out=t)
    np.floor(t, out=t)
    idx = t.astype(np.int64)
    if origin:
        idx -= origin
    return idx


@dataclass
class Segmentation:
    """The outcome of isolating the bag."""

    bag_mask: NDArray[np.bool_] | None  # per fused point: is it the bag
    footprint: NDArray[np.bool_] | None  # grid cells of the bag
    objects: int  # objects found on the belt (fixtures excluded)
    reason: ReasonCode = ReasonCode.NONE
    message: str = ""
    others: list[NDArray[np.bool_]] | None = None  # per object off the centre: its points


def point_spacing_m(
    xy: NDArray[np.floating], probe_cell_m: float = 0.02, among: NDArray[np.intp] | None = None
) -> float:
    """Typical distance between neighbouring points of a surface seen from above (m).

    The median number of points in the occupied cells of a coarse grid gives the density where there is
    data; a dense station view is ~1-3 mm, a voxel-thinned or hole-riddled real cloud can be ~1 cm.
    ``xy``: the points' x, y in its first two columns; ``among``: of its rows, only these (the same
    spacing as of ``xy[among]``, gathering only the subsample it is measured on).
    """
    n = xy.shape[0] if among is None else among.shape[0]
    if n < 10:
        return probe_cell_m
    # On a regular subsample of a dense cloud, each count scaled back by the sampling step.
    step = n // 20_000 + 1
    xy = xy[::step, :2] if among is None else take_rows(xy, among[::step])[:, :2]
    ij = np.floor((xy - np.array([xy[:, 0].min(), xy[:, 1].min()])) / probe_cell_m).astype(np.int64)
    width = int(ij[:, 1].max()) + 1
    counts = np.bincount(ij[:, 0] * width + ij[:, 1])
    counts = counts[counts > 0]
    return float(probe_cell_m / np.sqrt(max(float(median(counts)) * step, 1.0)))


def segmentation_grid(grid: Grid, spacing_m: float) -> Grid:
    """The grid to isolate objects on: the measurement grid, or coarser where the points are sparser.

    Occupancy on cells finer than the points' spacing is a sieve (every cell between two points is
    empty), which splits one object into dust; 1.5 × the spacing makes most cells of a surface hold a
    point."""
    cell = max(grid.cell_m, 1.5 * spacing_m)
    return Grid(grid.half_length_m, grid.half_width_m, cell) if cell > grid.cell_m else grid


def _occupancy(flat: NDArray[np.int64], grid: Grid) -> NDArray[np.uint8]:
    """Cells holding a point, from the points' flat cell indices (row × cols + col, all inside)."""
    rows, cols = grid.shape
    counts = np.bincount(flat, minlength=rows * cols)
    return (counts.reshape(rows, cols) > 0).astype(np.uint8)


def join_fragments(
    labels: NDArray[np.int32],
    n: int,
    belt_seen: NDArray[np.bool_],
    cell_height: NDArray[np.floating],
    max_gap_cells: int,
    min_cells: int,
) -> NDArray[np.int32]:
    """Relabel components that are fragments of one object: separated only by cells nobody saw.

    Holes in the depth (dark print, shine) split an object's top into pieces with no data between them,
    at the same height on either side; two objects have belt between them that the cameras see, or stand
    at different heights (a bag beside a side guard, whose gap the bag's own shadow hides).  A pair closer
    than ``max_gap_cells`` is joined when under a fifth of the cells in the gap between them show the belt
    and their heights beside the gap agree within 15 % (at least 15 mm).  Components that span the
    station along the belt (guards, frames) are never joined.
    """
    if n <= 2:
        return labels
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    cols = labels.shape[1]
    k = np.ones((2 * max_gap_cells + 1, 2 * max_gap_cells + 1), np.uint8)
    masks: dict[int, NDArray[np.bool_]] = {}
    grown: dict[int, NDArray[np.bool_]] = {}
    for lab in range(1, n):
        m = labels == lab
        if int(m.sum()) < min_cells // 4 or int(m.any(axis=0).sum()) >= SPANNING * cols:
            continue
        masks[lab] = m
        grown[lab] = cv2.dilate(m.astype(np.uint8), k).astype(bool)
    ids = sorted(masks)
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            gap = grown[a] & grown[b] & ~masks[a] & ~masks[b]
            if not gap.any() or not (grown[a] & masks[b]).any():
                continue
            if float(belt_seen[gap].mean()) >= 0.2:
                continue
            h_a = _finite_median(cell_height[masks[a] & grown[b]])
            h_b = _finite_median(cell_height[masks[b] & grown[a]])
            if h_a is None or h_b is None:  # a side with no height where they meet: no evidence to join
                continue
            if abs(h_a - h_b) <= max(0.015, 0.15 * max(h_a, h_b)):
                parent[root(b)] = root(a)
    if all(root(i) == i for i in range(n)):
        return labels
    lut = np.array([root(i) for i in range(n)], np.int32)
    out: NDArray[np.int32] = lut[labels]
    return out


def _finite_median(values: NDArray[np.floating]) -> float | None:
    """The median of the finite values, or None when there are none (no NaN-slice warning)."""
    finite = values[np.isfinite(values)]
    return float(median(finite)) if finite.size else None


def _object_labels(
    height_m: NDArray[np.floating],
    grid: Grid,
    flat: NDArray[np.int64],
    inside: NDArray[np.bool_],
    sel: NDArray[np.bool_],
    sel_flat: NDArray[np.int64],
    belt_band: float,
    max_gap_m: float,
) -> NDArray[np.int32]:
    """Connected components of the occupied cells (0: empty), fragments of one object joined.
    ``flat`` is each point's flat cell index (valid where ``inside``); ``sel`` marks the points above the
    belt, inside the grid, and ``sel_flat`` their cells."""
    occupied = _occupancy(sel_flat, grid)
    belt_seen = _occupancy(flat[inside & (np.abs(height_m) < belt_band)], grid).astype(bool)
    # Close pinholes, then open away thin strings (flying pixels, noise) that would bridge objects:
    # strings up to ~10 mm, or a cell on a coarse (sparse-data) grid.
    closed = cv2.morphologyEx(occupied, cv2.MORPH_CLOSE, _K3)
    open_px = max(3, round(0.010 / grid.cell_m) // 2 * 2 + 1)
    opened = cv2.morphologyEx(closed, cv2.MORPH_OPEN, np.ones((open_px, open_px), np.uint8))
    n, labels_raw = cv2.connectedComponents(opened, connectivity=8)
    labels: NDArray[np.int32] = np.asarray(labels_raw, np.int32)
    return join_fragments(
        labels, n, belt_seen, _flat_max_height(sel_flat, height_m[sel], grid),
        max(1, round(max_gap_m / grid.cell_m)), _min_cells(grid),
    )  # fmt: skip


def _min_cells(grid: Grid) -> int:
    """The fewest cells an object covers: 3 × 3 cm."""
    return int((0.03 / grid.cell_m) ** 2)


def _objects(labels: NDArray[np.int32], grid: Grid) -> tuple[list[int], list[int]]:
    """The labels of the objects (large enough, not spanning the station along the belt: guards and
    frames are not objects), and of those at the station centre."""
    cols = grid.shape[1]
    min_cells = _min_cells(grid)
    sizes = np.bincount(labels.ravel())
    # The labels found at the centre cells: a count per label, not a sort of them (np.unique).
    at_centre = np.bincount(labels.ravel().take(_near_centre(grid)), minlength=sizes.size) > 0
    kept: list[int] = []
    at_station: list[int] = []
    for lab in np.flatnonzero(sizes >= min_cells):
        if lab == 0:
            continue
        if int((labels == lab).any(axis=0).sum()) >= SPANNING * cols:
            continue
        kept.append(int(lab))
        if at_centre[lab]:
            at_station.append(int(lab))
    return kept, at_station


@functools.lru_cache(maxsize=8)
def _near_centre(grid: Grid) -> NDArray[np.intp]:
    """The flat indices of the cells whose centre is within `STATION_RADIUS_M` of the station centre
    (read-only)."""
    rows, cols = grid.shape
    rr, cc = np.mgrid[0:rows, 0:cols]
    centre_xy = grid.centres(rr.reshape(-1), cc.reshape(-1))
    near: NDArray[np.intp] = np.flatnonzero(np.hypot(centre_xy[:, 0], centre_xy[:, 1]) < STATION_RADIUS_M)
    near.setflags(write=False)
    return near


def segment_bag(
    points: NDArray[np.floating],
    height_m: NDArray[np.floating],
    grid: Grid,
    min_height_m: float,
    belt_band_m: float | None = None,
    max_gap_m: float = 0.03,
) -> Segmentation:
    """Find the one object at the station centre and the points that belong to it.

    ``grid`` is the grid to segment on (`segmentation_grid` for sparse data); points within
    ``belt_band_m`` of the belt (default: half of ``min_height_m``) are where the belt was seen, which is
    what keeps two objects apart when fragments of one are joined (`join_fragments`).
    """
    row, col, inside = grid.cells(points[:, :2])
    flat = row  # each point's cell, one index (meaningful where inside), in the rows' array
    flat *= grid.shape[1]
    flat += col
    sel = (height_m > min_height_m) & inside
    sel_flat = flat[sel]  # the objects' points' cells, taken once
    belt_band = 0.5 * min_height_m if belt_band_m is None else belt_band_m
    labels = _object_labels(height_m, grid, flat, inside, sel, sel_flat, belt_band, max_gap_m)
    kept, at_station = _objects(labels, grid)
    objects = len(kept)
    if not at_station:
        msg = (
            "nothing stands on the belt at the station"
            if objects == 0
            else (f"{objects} object(s) on the belt, none at the station centre")
        )
        others = []
        sel_labels = labels.ravel().take(sel_flat)
        for lab in kept:
            m = np.zeros(points.shape[0], bool)
            m[sel] = sel_labels == lab
            others.append(m)
        return Segmentation(None, None, objects, ReasonCode.NO_BAG, msg, others)
    if len(at_station) > 1:
        return Segmentation(
            None,
            None,
            objects,
            ReasonCode.MULTIPLE_OBJECTS,
            f"{len(at_station)} separate objects at the station",
        )
    footprint = labels == at_station[0]
    rows, cols = grid.shape
    r_idx = np.nonzero(footprint.any(axis=1))[0]
    c_idx = np.nonzero(footprint.any(axis=0))[0]
    if c_idx[0] == 0 or r_idx[0] == 0 or c_idx[-1] >= cols - 1 or r_idx[-1] >= rows - 1:
        return Segmentation(
            None, footprint, objects, ReasonCode.BAG_PARTIAL, "the bag reaches the edge of the station region"
        )
    grown = cv2.dilate(footprint.astype(np.uint8), _K3).astype(bool)
    bag = np.zeros(points.shape[0], bool)
    bag[sel] = grown.ravel().take(sel_flat)
    return Segmentation(bag, footprint, objects)


def cell_max_height(xy: NDArray[np.floating], h: NDArray[np.floating], grid: Grid) -> NDArray[np.floating]:
    """Highest point per grid cell (NaN where empty)."""
    row, col, inside = grid.cells(xy)
    return _flat_max_height(row[inside] * grid.shape[1] + col[inside], h[inside], grid)


def _flat_max_height(flat: NDArray[np.int64], h: NDArray[np.floating], grid: Grid) -> NDArray[np.floating]:
    """`cell_max_height` from the points' flat cell indices (row × cols + col, all inside)."""
    rows, cols = grid.shape
    out = np.full(rows * cols, -np.inf, h.dtype)  # h's own type: `ufunc.at` is slow when it casts
    np.maximum.at(out, flat, h)
    out[out == -np.inf] = np.nan
    return out.reshape(rows, cols)


def height_map(
    xy: NDArray[np.floating], h: NDArray[np.floating], grid: Grid
) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """Median height per grid cell (NaN where empty) and the point count per cell."""
    row, col, inside = grid.cells(xy)
    rows, cols = grid.shape
    flat = row[inside] * cols + col[inside]
    hv = h[inside]
    out = np.full(rows * cols, np.nan)
    counts = np.zeros(rows * cols, np.int32)
    if flat.size == 0:
        return out.reshape(rows, cols), counts.reshape(rows, cols)
    # One sort on cell + height scaled into [0, 1): by cell, and by height within a cell.  Keys tie
    # only for equal heights in one cell, so an unstable sort (3× faster) picks the same values.
    lo, span = float(hv.min()), float(np.ptp(hv)) + 1e-9
    order = np.argsort(flat + 0.999 * (hv - lo) / span)
    flat, hv = flat[order], hv[order]
    start = np.flatnonzero(np.r_[True, flat[1:] != flat[:-1]])
    cnt = np.diff(np.r_[start, flat.size])
    uniq = flat[start]
    med = hv[start + cnt // 2]
    out[uniq] = med
    counts[uniq] = cnt
    return out.reshape(rows, cols), counts.reshape(rows, cols)
