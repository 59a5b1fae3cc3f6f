"""The detector's input: the depth render letterboxed and scaled, made without full-size copies but
value for value the input the model was trained on (`rgb_to_input(colorize_depth(depth))`)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.vision.detector.spec import INPUT_SIZE_PX, depth_to_input, rgb_to_input
from edge.vision.render import colorize_depth, colorize_depth_bgr
from tests.conftest import rendered


@pytest.mark.parametrize("shape", ["640x480", "1280x720", "400x480"])
def test_the_fast_input_is_the_trained_input_bit_for_bit(shape: str) -> None:
    _, capture, _ = rendered(600, 400, 200, 20.0)
    w, h = (int(x) for x in shape.split("x"))
    for frame in capture.frames:
        depth = frame.depth_m
        depth = (
            depth[:, :w] if w < depth.shape[1] else cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        )
        fast, trained = depth_to_input(depth), rgb_to_input(colorize_depth(depth))
        assert fast.shape == trained.shape == (1, 3, INPUT_SIZE_PX, INPUT_SIZE_PX)
        assert fast.dtype == np.float32 and fast.flags.c_contiguous
        assert np.array_equal(fast, trained)


def test_the_bgr_render_is_the_rgb_render_reversed() -> None:
    depth = np.linspace(0.0, 2.0, 48 * 64, dtype=np.float32).reshape(48, 64)
    assert np.array_equal(colorize_depth_bgr(depth)[:, :, ::-1], colorize_depth(depth))
    assert colorize_depth(depth).flags.c_contiguous
