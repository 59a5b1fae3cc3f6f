"""A 16-bit depth PNG (camera Z in integer units) with its intrinsics in a JSON file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from edge.vision.recordings.base import ReadOptions, RecordedView, RecordingError

DEFAULT_DEPTH_SCALE = 0.001  # the RealSense default: the PNG holds millimetres


def read_depth_png_view(path: Path, options: ReadOptions) -> RecordedView:
    """One view from a uint16 depth PNG; the intrinsics are required (``--intrinsics``)."""
    intr = options.intrinsics
    if intr is None:
        raise RecordingError(f"{path}: a depth PNG needs its camera's intrinsics (--intrinsics FILE.json)")
    data = np.fromfile(path, dtype=np.uint8)
    if data.size == 0:
        raise RecordingError(f"{path}: depth image is empty")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RecordingError(f"{path}: not a readable PNG (corrupt or another format)")
    if img.ndim != 2:
        raise RecordingError(f"{path}: depth must be single-channel, got {img.shape[2]} channels")
    if img.dtype != np.uint16:
        raise RecordingError(f"{path}: depth must be 16-bit, got {img.dtype.itemsize * 8}-bit")
    if img.shape != (intr.height, intr.width):
        raise RecordingError(
            f"{path}: depth is {img.shape[1]}×{img.shape[0]}, intrinsics say {intr.width}×{intr.height}"
        )
    scale = options.depth_scale if options.depth_scale is not None else DEFAULT_DEPTH_SCALE
    depth = img.astype(np.float32) * np.float32(scale)
    if not np.any(depth > 0):
        raise RecordingError(f"{path}: no pixel has depth")
    return RecordedView(depth, intr, str(path), notes=(f"depth PNG, {scale:g} m per unit",))
