"""A 16-bit depth PNG (camera Z in integer units) with its intrinsics in a JSON file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edge.errors import CaptureError
from edge.vision.capture import decode_depth_png
from edge.vision.recordings.base import ReadOptions, RecordedView, RecordingError

DEFAULT_DEPTH_SCALE = 0.001  # the RealSense default: the PNG holds millimetres


def read_depth_png_view(path: Path, options: ReadOptions) -> RecordedView:
    """One view from a uint16 depth PNG; the intrinsics are required (``--intrinsics``)."""
    intr = options.intrinsics
    if intr is None:
        raise RecordingError(f"{path}: a depth PNG needs its camera's intrinsics (--intrinsics FILE.json)")
    try:
        img = decode_depth_png(path, intr)
    except RecordingError:
        raise
    except CaptureError as exc:
        raise RecordingError(str(exc)) from None
    scale = options.depth_scale if options.depth_scale is not None else DEFAULT_DEPTH_SCALE
    depth = img.astype(np.float32) * np.float32(scale)
    if not np.any(depth > 0):
        raise RecordingError(f"{path}: no pixel has depth")
    return RecordedView(depth, intr, str(path), notes=(f"depth PNG, {scale:g} m per unit",))
