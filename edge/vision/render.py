"""Colour-render a depth image, as the paper did: the detector's input and the snapshot's picture."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

RENDER_NEAR_M = 0.2  # red: the nearest depth the colours tell apart
RENDER_FAR_M = 1.6  # blue: the farthest


def colorize_depth(
    depth_m: NDArray[np.floating], near_m: float = RENDER_NEAR_M, far_m: float = RENDER_FAR_M
) -> NDArray[np.uint8]:
    """Map depth to a JET-like RGB image (near = red, far = blue); no data is black.  Returns H×W×3 RGB."""
    return np.ascontiguousarray(colorize_depth_bgr(depth_m, near_m, far_m)[:, :, ::-1])


def colorize_depth_bgr(
    depth_m: NDArray[np.floating], near_m: float = RENDER_NEAR_M, far_m: float = RENDER_FAR_M
) -> NDArray[np.uint8]:
    """`colorize_depth` in OpenCV's BGR order, without the copy that reverses it (the detector
    reverses the channels on its small input instead: the same pixels, a twelfth of the work)."""
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be a 2-D array, got shape {depth_m.shape}")
    if not far_m > near_m:
        raise ValueError(f"far_m ({far_m}) must exceed near_m ({near_m})")
    # In place, one temporary: the same arithmetic as `255 * clip((far - d) / (far - near), 0, 1)`.
    scaled = np.subtract(far_m, depth_m)
    np.divide(scaled, far_m - near_m, out=scaled)
    np.clip(scaled, 0.0, 1.0, out=scaled)
    np.multiply(scaled, 255.0, out=scaled)
    bgr = cv2.applyColorMap(scaled.astype(np.uint8), cv2.COLORMAP_JET)
    out = np.zeros_like(bgr)  # no data stays black: only the valid pixels are copied
    cv2.copyTo(bgr, (depth_m > 0).view(np.uint8), out)
    return np.asarray(out, np.uint8)
