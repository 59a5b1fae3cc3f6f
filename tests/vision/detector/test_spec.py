"""The detector's input: the depth render letterboxed and scaled, made without full-size copies but
value for value the input the model was trained on (`rgb_to_input(colorize_depth(depth))`); and the
depth-averaged input (``"depth_mean"``), made from depth and trained on renders taken back to depth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from edge.vision.detector.spec import (
    INPUT_RESIZE,
    INPUT_SIZE_PX,
    Resize,
    check_resize,
    depth_from_render,
    depth_to_input,
    letterbox_rgb,
    rgb_to_input,
)
from edge.vision.render import RENDER_FAR_M, RENDER_NEAR_M, colorize_depth, colorize_depth_bgr
from tests.conftest import rendered


def _views_at(shape: str) -> list[NDArray[np.float32]]:
    """A rendered bag's three views at ``shape`` (W×H): cropped when narrower, resized (nearest) when
    larger."""
    _, capture, _ = rendered(600, 400, 200, 20.0)
    w, h = (int(x) for x in shape.split("x"))
    return [
        np.asarray(
            f.depth_m[:, :w]
            if w < f.depth_m.shape[1]
            else cv2.resize(f.depth_m, (w, h), interpolation=cv2.INTER_NEAREST),
            np.float32,
        )
        for f in capture.frames
    ]


@pytest.mark.parametrize("resize", ["area", "nearest"])
@pytest.mark.parametrize("shape", ["640x480", "1280x720", "400x480"])
def test_the_fast_input_is_the_trained_input_bit_for_bit(shape: str, resize: Resize) -> None:
    for depth in _views_at(shape):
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


def test_models_are_trained_on_depth_averaged_inputs_and_a_bad_resize_is_named() -> None:
    assert INPUT_RESIZE == "depth_mean"  # "nearest" was tried and lost held-out mAP (docs/detector.md)
    assert check_resize("area") == "area"
    with pytest.raises(ValueError, match=r"input resize 'cubic' is not one of area, nearest, depth_mean"):
        check_resize("cubic")
    with pytest.raises(ValueError, match="cubic"):
        depth_to_input(np.zeros((480, 640), np.float32), resize="cubic")  # type: ignore[arg-type]


def _jet(depth_m: float) -> NDArray[np.float32]:
    """The render's colour of one depth, RGB in 0..1 as the network sees it."""
    return colorize_depth(np.full((1, 1), depth_m, np.float32))[0, 0].astype(np.float32) / np.float32(255.0)


def test_depth_mean_colours_each_pixel_by_its_mean_valid_depth_darkened_by_its_valid_share() -> None:
    depth = np.full((480, 640), 0.8, np.float32)
    whole = depth_to_input(depth, resize="depth_mean")
    assert whole.shape == (1, 3, INPUT_SIZE_PX, INPUT_SIZE_PX) and whole.dtype == np.float32
    np.testing.assert_allclose(whole[0, :, 100, 100], _jet(0.8), atol=1e-6)
    # A constant depth has the same input either way: averaging one colour is that colour.
    np.testing.assert_allclose(whole, depth_to_input(depth, resize="area"), atol=1e-6)
    depth[:, 1::2] = 0.0  # every other column without data: half the share, the same mean depth
    half = depth_to_input(depth, resize="depth_mean")
    np.testing.assert_allclose(half[0, :, 100, 100], _jet(0.8) * 0.5, atol=1e-6)
    left = np.zeros((480, 640), np.float32)
    left[:, 320:] = 1.2  # the left half without data is black; the right half keeps its colour
    out = depth_to_input(left, resize="depth_mean")
    assert not out[0, :, :, :170].any()
    np.testing.assert_allclose(out[0, :, 200, 300], _jet(1.2), atol=1e-6)
    assert np.all(out >= 0.0) and np.all(out <= 1.0)


def test_depth_mean_letterboxes_a_wide_view_with_black_and_takes_depth_outside_the_colours() -> None:
    depth = np.full((480, 848), 0.7, np.float32)
    out = depth_to_input(depth, resize="depth_mean")  # padded to 848×636: 78 rows of black above
    assert not out[0, :, :40].any() and not out[0, :, -40:].any()
    np.testing.assert_allclose(out[0, :, 176, 176], _jet(0.7), atol=1e-6)
    beyond = depth_to_input(np.full((480, 640), 3.0), resize="depth_mean")  # float64, past far: blue
    np.testing.assert_allclose(beyond[0, :, 10, 10], _jet(3.0), atol=1e-6)
    near = depth_to_input(np.full((240, 320), 0.05, np.float32), resize="depth_mean")  # k = 1: red
    np.testing.assert_allclose(near[0, :, 10, 10], _jet(0.05), atol=1e-6)


@pytest.mark.parametrize("shape", ["640x480", "1280x720", "400x480"])
def test_depth_mean_from_a_render_is_the_input_of_the_depth_it_shows(shape: str) -> None:
    """Training reads renders: taken back to depth (each colour to its bin's middle), a render gives
    bit for bit the input of that depth; of the simulator's own depth it differs by a colour step."""
    for depth in _views_at(shape):
        shown = depth_from_render(colorize_depth(depth))
        assert np.array_equal(colorize_depth(shown), colorize_depth(depth))  # the same render
        assert np.array_equal(shown > 0, depth > 0)
        inside = (depth > RENDER_NEAR_M) & (depth < RENDER_FAR_M)
        assert np.abs(shown - depth)[inside].max() <= (RENDER_FAR_M - RENDER_NEAR_M) / 255 / 2 + 1e-6
        trained = rgb_to_input(colorize_depth(depth), resize="depth_mean")
        np.testing.assert_array_equal(trained, depth_to_input(shown, resize="depth_mean"))
        stored = letterbox_rgb(colorize_depth(depth), resize="depth_mean")  # training's bytes
        assert stored.shape == (INPUT_SIZE_PX, INPUT_SIZE_PX, 3) and stored.dtype == np.uint8
        assert np.abs(stored.transpose(2, 0, 1) / 255.0 - trained[0]).max() <= 0.5 / 255 + 1e-6
        station = depth_to_input(depth, resize="depth_mean")
        assert np.abs(station - trained).mean() < 2e-3
        assert np.abs(station - depth_to_input(depth, resize="area")).mean() < 0.02  # near the old input


def test_a_render_with_a_drawing_on_it_takes_the_nearest_colour_and_a_bad_one_is_named() -> None:
    rgb = colorize_depth(np.full((4, 4), 0.9, np.float32))
    rgb[0, 0] = (255, 0, 255)  # magenta is not a JET colour
    rgb[1, 1] = rgb[1, 1] // 2 * 2 + 1  # one step off a colour (a lossy file)
    rgb[2, 2] = 0
    depth = depth_from_render(rgb)
    assert depth.dtype == np.float32 and depth[2, 2] == 0.0
    assert abs(float(depth[1, 1]) - 0.9) < 0.05 and 0.2 <= depth[0, 0] <= 1.6
    np.testing.assert_allclose(depth[3, 3], 0.9, atol=(RENDER_FAR_M - RENDER_NEAR_M) / 255)
    with pytest.raises(ValueError, match=r"render must be H×W×3 uint8, got \(4, 4\) uint8"):
        depth_from_render(rgb[:, :, 0])


@pytest.mark.parametrize("shape", [(480, 640), (636, 848), (960, 1280), (481, 640), (240, 321)])
def test_the_valid_share_averaged_in_bytes_is_the_float_share(shape: tuple[int, int]) -> None:
    # Where k divides the frame, the valid mask is averaged as bytes (255 per valid pixel) and each
    # block's byte mapped back to the float mask's average: the same shares, on sparse and full frames.
    from edge.vision.detector.spec import _block_means

    rng = np.random.default_rng(shape[1])
    for holes in (0.0, 0.3, 0.9, 1.0):
        frame = rng.uniform(0.2, 3.0, shape).astype(np.float32)
        frame[rng.random(shape) < holes] = 0.0
        frame[: shape[0] // 4, : shape[1] // 3] = -1.0  # negative: no data, as 0
        k = 4 if shape[1] == 1280 else 2
        depth, share = _block_means(frame, k)
        blocks = (round(shape[1] / k), round(shape[0] / k))
        _, valid = cv2.threshold(frame, 0.0, 1.0, cv2.THRESH_BINARY)
        assert share.dtype == np.float32 and share.shape == blocks[::-1]
        np.testing.assert_array_equal(share, cv2.resize(valid, blocks, interpolation=cv2.INTER_AREA))
        np.testing.assert_array_equal(depth, cv2.resize(frame, blocks, interpolation=cv2.INTER_AREA))


def test_the_block_share_table_maps_each_count_s_byte_to_its_share_and_gives_up_when_bytes_collide() -> None:
    from edge.vision.detector.spec import _block_share_lut

    quarters = _block_share_lut(2)
    assert quarters is not None
    np.testing.assert_array_equal(quarters[0, [0, 64, 128, 191, 255]], [0.0, 0.25, 0.5, 0.75, 1.0])
    # 16×16 blocks have 257 counts for 256 bytes: two must share one, and the float path is taken.
    assert _block_share_lut(16) is None


@pytest.mark.parametrize("resize", ["depth_mean", "area", "nearest"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("shape", [(480, 640), (240, 320), (480, 848)])
def test_an_input_is_not_made_from_nan_or_infinite_depth(
    resize: Resize, bad: float, shape: tuple[int, int]
) -> None:
    from edge.vision.detector.spec import NonFiniteDepthError

    depth = np.ones(shape, np.float32)
    depth[shape[0] // 2, shape[1] // 3] = bad
    with pytest.raises(NonFiniteDepthError, match="NaN or infinite values; use 0 for no data"):
        depth_to_input(depth, resize=resize)


def test_huge_finite_depths_that_overflow_a_block_sum_are_still_taken() -> None:
    # The check reads the blocks' averages; a block past float32's range sends it to the frame itself.
    depth = np.full((480, 640), 3e38, np.float32)
    x = depth_to_input(depth, resize="depth_mean")
    assert x.shape == (1, 3, INPUT_SIZE_PX, INPUT_SIZE_PX) and np.isfinite(x).all()
