"""An independent size estimate of a rigid box from its top face alone: the reference for real clouds.

Real recordings come with no true sizes, so the pipeline is checked against a reference that rests on
different evidence: the box's top face, which a camera above sees square on and well.  Its plane
(seeded numpy RANSAC, 1 cm) and inliers, the fragments of it that holes split off joined back, its
minimum-area rectangle, and the 0.5-99.5 % extents of its points in that rectangle's frame, plus one
point spacing (a sampled surface ends on average half a spacing inside each true edge) give L and W;
the top's median height over the floor in a ring around the box gives H.  The pipeline's sides, by
contrast, come from faces, free space and the rim, per side, in its own footprint frame.

Its own uncertainty is about a point spacing per dimension on the real clouds (two views of one box
disagree by 10-15 mm), which is why the tests hold the pipeline to ±5 %, not to millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.errors import PipelineError
from edge.vision.capture import Capture
from edge.vision.pipeline import frame_pose
from edge.vision.plane import dominant_plane
from edge.vision.pose import transform_points
from edge.vision.segment import point_spacing_m

SEARCH_RADIUS_M = 0.6  # around the station centre, where the import put the box
TOP_TOLERANCE_M = 0.01


@dataclass(frozen=True)
class BoxReference:
    length_mm: float
    width_mm: float
    height_mm: float
    top_points: int
    spacing_mm: float

    def as_json(self) -> dict[str, float | int]:
        return {
            "length_mm": round(self.length_mm, 1),
            "width_mm": round(self.width_mm, 1),
            "height_mm": round(self.height_mm, 1),
            "top_points": self.top_points,
            "spacing_mm": round(self.spacing_mm, 1),
        }


def world_points(capture: Capture, rig: object | None = None) -> NDArray[np.float64]:
    """Every valid pixel of every view, in the station's world frame (the views must carry poses)."""
    out = []
    i = capture.intrinsics
    for fr in capture.frames:
        if fr.camera_to_world is None:
            raise PipelineError(f"{fr.name or fr.angle_deg}: the box reference needs views with poses")
        pose = fr.camera_to_world if rig is None else frame_pose(fr, rig)  # type: ignore[arg-type]
        v, u = np.nonzero(fr.depth_m > 0)
        z = fr.depth_m[v, u].astype(np.float64)
        cam = np.stack([(u - i.cx) * z / i.fx, (v - i.cy) * z / i.fy, z], axis=1)
        out.append(transform_points(pose, cam))
    return np.concatenate(out)


def top_face_reference(points: NDArray[np.float64], seed: int = 0) -> BoxReference:
    """The reference size of the box standing at the station centre (see the module docstring)."""
    w = points[np.hypot(points[:, 0], points[:, 1]) < SEARCH_RADIUS_M]
    h = w[:, 2]
    above = h > 0.03
    if int(above.sum()) < 50:
        raise PipelineError("box reference: nothing stands 3 cm above the floor near the station centre")
    cand = w[h > 0.6 * float(np.percentile(h[above], 99.0))]
    n, d = dominant_plane(cand, TOP_TOLERANCE_M, np.random.default_rng(seed), iterations=1000)
    if n[2] < 0:
        n, d = -n, -d
    top = cand[np.abs(cand @ n + d) < TOP_TOLERANCE_M]
    # The top's largest blob on a 1 cm grid, and the fragments holes split off it (within 3 cm).
    xy = top[:, :2]
    ij = np.floor((xy - xy.min(axis=0)) / 0.01).astype(np.int64)
    grid = np.zeros((int(ij[:, 1].max()) + 1, int(ij[:, 0].max()) + 1), np.uint8)
    grid[ij[:, 1], ij[:, 0]] = 1
    closed = np.asarray(cv2.morphologyEx(grid, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)), np.uint8)
    count, labels = cv2.connectedComponents(closed)
    lab = labels[ij[:, 1], ij[:, 0]]
    biggest = int(np.bincount(lab[lab > 0]).argmax())
    near = cv2.dilate((labels == biggest).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    keep = [k for k in range(1, count) if bool(near[labels == k].any())]
    top = top[np.isin(lab, keep)]
    xy = top[:, :2]
    spacing = point_spacing_m(xy)
    (cx, cy), (a, b), ang = cv2.minAreaRect(xy.astype(np.float32))
    t = np.radians(ang)
    rot = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
    q = (xy - [cx, cy]) @ rot.T
    ext = np.percentile(q, 99.5, axis=0) - np.percentile(q, 0.5, axis=0) + spacing
    rel = np.abs((w[:, :2] - [cx, cy]) @ rot.T) / (np.array([a, b]) / 2.0)
    ring = (rel.max(axis=1) > 1.3) & (rel.max(axis=1) < 2.5) & (np.abs(h) < 0.03)
    floor = float(np.median(h[ring])) if int(ring.sum()) >= 20 else 0.0
    return BoxReference(
        length_mm=float(ext.max()) * 1000.0,
        width_mm=float(ext.min()) * 1000.0,
        height_mm=(float(np.median(top[:, 2])) - floor) * 1000.0,
        top_points=int(top.shape[0]),
        spacing_mm=spacing * 1000.0,
    )
