"""The detector's input: the depth render letterboxed and scaled, made without full-size copies but
value for value the input the model was trained on (`rgb_to_input(colorize_depth(depth))`)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.vision.detector.spec import (
    INPUT_RESIZE,
    INPUT_SIZE_PX,
    Resize,
    check_resize,
    depth_to_input,
    rgb_to_input,
)
from edge.vision.render import colorize_depth, colorize_depth_bgr
from tests.conftest import rendered


@pytest.mark.parametrize("resize", ["area", "nearest"])
@pytest.mark.parametrize("shape", ["640x480", "1280x720", "400x480"])
def test_the_fast_input_is_the_trained_input_bit_for_bit(shape: str, resize: Resize) -> None:
    _, capture, _ = rendered(600, 400, 200, 20.0)
    w, h = (int(x) for x in shape.split("x"))
    for frame in capture.frames:
        depth = frame.depth_m
        depth = (
            depth[:, :w] if w < depth.shape[1] else cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        )
        fast = depth_to_input(depth, resize=resize)
        trained = rgb_to_input(colorize_depth(depth), resize=resize)
        assert fast.shape == trained.shape == (1, 3, INPUT_SIZE_PX, INPUT_SIZE_PX)
        assert fast.dtype == np.float32 and fast.flags.c_contiguous
        assert np.array_equal(fast, trained)


def test_the_bgr_render_is_the_rgb_render_reversed() -> None:
    depth = np.linspace(0.0, 2.0, 48 * 64, dtype=np.float32).reshape(48, 64)
    assert np.array_equal(colorize_depth_bgr(depth)[:, :, ::-1], colorize_depth(depth))
    assert colorize_depth(depth).flags.c_contiguous


def test_a_float64_depth_and_one_with_no_data_take_the_render_s_colours() -> None:
    depth = np.linspace(-0.1, 2.0, 480 * 640).reshape(480, 640)  # float64, through 0, near and far
    depth[depth < 0] = 0.0
    depth[::7, ::5] = 0.0
    for resize in ("area", "nearest"):
        trained = rgb_to_input(colorize_depth(depth), resize=resize)
        assert np.array_equal(depth_to_input(depth, resize=resize), trained)


def test_models_are_trained_on_area_resized_renders_and_a_bad_resize_is_named() -> None:
    assert INPUT_RESIZE == "area"  # "nearest" was tried and lost held-out mAP (docs/detector.md)
    assert check_resize("area") == "area"
    with pytest.raises(ValueError, match=r"input resize 'cubic' is not one of area, nearest"):
        check_resize("cubic")
    with pytest.raises(ValueError, match="cubic"):
        depth_to_input(np.zeros((480, 640), np.float32), resize="cubic")  # type: ignore[arg-type]
