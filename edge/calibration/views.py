"""Per-view geometry shared by the calibrations: all valid points of a frame, in camera and world."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from edge.vision.capture import CaptureFrame, Intrinsics
from edge.vision.frames import drop_flying_pixels
from edge.vision.pose import Mat4, transform_points


@dataclass
class FramePoints:
    """Every valid pixel of one frame inside the pass-through range, deprojected."""

    angle_deg: float
    cam: NDArray[np.float64]
    world: NDArray[np.float64]
    u: NDArray[np.int32]
    v: NDArray[np.int32]


def frame_points(
    frame: CaptureFrame, intr: Intrinsics, camera_to_world: Mat4, min_range_m: float, max_range_m: float
) -> FramePoints:
    """Deproject a whole frame (flying pixels dropped) with the given pose."""
    d = drop_flying_pixels(frame.depth_m)
    v, u = np.nonzero((d > min_range_m) & (d < max_range_m))
    z = d[v, u].astype(np.float64)
    cam = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], axis=1)
    return FramePoints(
        frame.angle_deg, cam, transform_points(camera_to_world, cam), u.astype(np.int32), v.astype(np.int32)
    )
