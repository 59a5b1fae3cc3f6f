"""What training and inference must agree on: classes, input size, strides, and the input rendering."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.render import colorize_depth

CLASSES: tuple[str, ...] = ("bag", "bag_partial")
INPUT_SIZE_PX = 352
STRIDES: tuple[int, ...] = (16, 32)
ANCHORS_PER_LEVEL = 3
IMAGE_WIDTH_PX = 640
IMAGE_HEIGHT_PX = 480


def rgb_to_input(rgb: NDArray[np.uint8], size_px: int = INPUT_SIZE_PX) -> NDArray[np.float32]:
    """Plain-resize an H×W×3 RGB render to the square network input, scaled to 0..1, as 1×3×S×S."""
    resized = cv2.resize(rgb, (size_px, size_px), interpolation=cv2.INTER_AREA)
    chw = resized.transpose(2, 0, 1).astype(np.float32) * np.float32(1.0 / 255.0)
    return np.ascontiguousarray(chw[None])


def depth_to_input(depth_m: NDArray[np.floating], size_px: int = INPUT_SIZE_PX) -> NDArray[np.float32]:
    """The detector's input for a depth image: the station's colour render, resized (see rgb_to_input)."""
    return rgb_to_input(colorize_depth(depth_m), size_px)
