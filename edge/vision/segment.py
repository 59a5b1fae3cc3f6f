"""Isolate the bag: what stands above the belt, split into objects on a height-map grid."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.results import ReasonCode

STATION_RADIUS_M = 0.05  # an object covering a cell this close to the station centre is "at the station"


@dataclass(frozen=True)
class Grid:
    """A square-cell grid over the station region of the belt."""

    half_length_m: float
    half_width_m: float
    cell_m: float

    @property
    def shape(self) -> tuple[int, int]:
        """(rows along Y, columns along X)."""
        return int(np.ceil(2 * self.half_width_m / self.cell_m)), int(
            np.ceil(2 * self.half_length_m / self.cell_m)
        )

    def cells(
        self, xy: NDArray[np.float64]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        """(row, col, inside) for each XY point."""
        col = np.floor((xy[:, 0] + self.half_length_m) / self.cell_m).astype(np.int64)
        row = np.floor((xy[:, 1] + self.half_width_m) / self.cell_m).astype(np.int64)
        rows, cols = self.shape
        inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        return row, col, inside

    def centres(self, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> NDArray[np.float64]:
        return np.stack(
            [(cols + 0.5) * self.cell_m - self.half_length_m, (rows + 0.5) * self.cell_m - self.half_width_m],
            axis=1,
        )


@dataclass
class Segmentation:
    """The outcome of isolating the bag."""

    bag_mask: NDArray[np.bool_] | None  # per fused point: is it the bag
    footprint: NDArray[np.bool_] | None  # grid cells of the bag
    objects: int  # objects found on the belt (fixtures excluded)
    reason: ReasonCode = ReasonCode.NONE
    message: str = ""
    others: list[NDArray[np.bool_]] | None = None  # per object off the centre: its points


def segment_bag(
    points: NDArray[np.float64],
    height_m: NDArray[np.float64],
    grid: Grid,
    min_height_m: float,
) -> Segmentation:
    """Find the one object at the station centre and the points that belong to it."""
    obj = height_m > min_height_m
    row, col, inside = grid.cells(points[:, :2])
    sel = obj & inside
    rows, cols = grid.shape
    counts = np.zeros(rows * cols, np.int32)
    np.add.at(counts, row[sel] * cols + col[sel], 1)
    occupied = (counts.reshape(rows, cols) > 0).astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    # Close pinholes, then open away thin strings (flying pixels, noise) that would bridge objects.
    closed = cv2.morphologyEx(occupied, cv2.MORPH_CLOSE, k)
    opened = cv2.morphologyEx(closed, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
    min_cells = int((0.03 / grid.cell_m) ** 2)
    rr, cc = np.mgrid[0:rows, 0:cols]
    centre_xy = grid.centres(rr.reshape(-1), cc.reshape(-1)).reshape(rows, cols, 2)
    near_centre = np.hypot(centre_xy[..., 0], centre_xy[..., 1]) < STATION_RADIUS_M
    at_station: list[int] = []
    objects = 0
    for lab in range(1, n):
        x, y, w, h, area = stats[lab]
        if area < min_cells:
            continue
        if w >= 0.95 * cols:  # spans the whole station along the belt: a guard or frame, not a bag
            continue
        objects += 1
        if np.any(near_centre & (labels == lab)):
            at_station.append(lab)
    if not at_station:
        msg = (
            "nothing stands on the belt at the station"
            if objects == 0
            else (f"{objects} object(s) on the belt, none at the station centre")
        )
        others = []
        for lab in range(1, n):
            if stats[lab][4] >= min_cells and stats[lab][2] < 0.95 * cols:
                m = np.zeros(points.shape[0], bool)
                m[sel] = labels[row[sel], col[sel]] == lab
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
    lab = at_station[0]
    footprint = labels == lab
    x, y, w, h, _ = stats[lab]
    if x == 0 or y == 0 or x + w >= cols or y + h >= rows:
        return Segmentation(
            None, footprint, objects, ReasonCode.BAG_PARTIAL, "the bag reaches the edge of the station region"
        )
    grown = cv2.dilate(footprint.astype(np.uint8), k).astype(bool)
    bag = np.zeros(points.shape[0], bool)
    bag[sel] = grown[row[sel], col[sel]]
    return Segmentation(bag, footprint, objects)


def height_map(
    xy: NDArray[np.float64], h: NDArray[np.float64], grid: Grid
) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """Median height per grid cell (NaN where empty) and the point count per cell."""
    row, col, inside = grid.cells(xy)
    rows, cols = grid.shape
    flat = row[inside] * cols + col[inside]
    hv = h[inside]
    order = np.lexsort((hv, flat))
    flat, hv = flat[order], hv[order]
    uniq, start, cnt = np.unique(flat, return_index=True, return_counts=True)
    med = hv[start + cnt // 2]
    out = np.full(rows * cols, np.nan)
    out[uniq] = med
    counts = np.zeros(rows * cols, np.int32)
    counts[uniq] = cnt
    return out.reshape(rows, cols), counts.reshape(rows, cols)
