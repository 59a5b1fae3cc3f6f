"""What training and inference must agree on: classes, input size, strides, and the input rendering.

The network sees the station's colour render of a depth image, letterboxed: a view of another
aspect ratio than the training views' (640×480, 4:3) is padded with the "no data" colour (black) to
that aspect ratio, centred, before the plain resize to the square input, so a bag keeps the shape it
had in training.  A view of the training aspect ratio is not padded at all.  `Letterbox` says where
the view sits in the padded frame, and maps boxes between the view's pixels and the input's.

The resize is the model's (its metadata says which, `Resize`; a model that does not say was
trained on ``"area"``).  ``"area"`` averages the render's colours over each input pixel, which
needs the full-size render.  ``"nearest"`` picks pixels, and picking pixels commutes with colouring
them, so the depth image is resized first and only the input's 352×352 pixels are coloured: value
for value the resized render such a model was trained on, at a third of the cost.

``"depth_mean"`` averages depth instead of colour: the frame's depth and its validity are averaged
over k×k blocks (k = the frame's width over the input's, rounded: 2 for 640×480, OpenCV's integer
path), resized bilinearly to S×S, and each input pixel takes the colour of its mean valid depth,
darkened by its valid share, as averaging colours with black holes darkens them.  Only the S×S
input is coloured: ~0.5 ms on one core, against ~3.5 ms for ``"area"``'s full-size render and area
resize.  Training reads renders (PNG): `depth_from_render` takes a render back to depth, each colour
to the middle of its depth bin, and the input is made from that (`letterbox_rgb`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.vision.render import RENDER_FAR_M, RENDER_NEAR_M, colorize_depth_bgr

CLASSES: tuple[str, ...] = ("bag", "bag_partial")
INPUT_SIZE_PX = 352
STRIDES: tuple[int, ...] = (16, 32)
ANCHORS_PER_LEVEL = 3
IMAGE_WIDTH_PX = 640
IMAGE_HEIGHT_PX = 480
TRAINING_ASPECT: tuple[int, int] = (IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX)
ASPECT_TOLERANCE = 0.01  # relative width/height mismatch still taken as the training views' aspect
Resize = Literal["area", "nearest", "depth_mean"]
RESIZES: tuple[Resize, ...] = ("area", "nearest", "depth_mean")
# What `edge train detector` trains on (a model's metadata says its own).  "nearest" cut the input's
# preparation from ~3.5 to ~1.3 ms, but fine-tuned on it the model lost held-out mAP (0.9955 to
# 0.9903; 0.9944 to 0.9854 with artefacts: picking pixels of a sparse view keeps its holes, where
# averaging filled them in).  "depth_mean" averages too, in ~0.5 ms (docs/detector.md, "The input's
# resize").
INPUT_RESIZE: Resize = "depth_mean"
INPUT_RESIZE_TEXT: dict[Resize, str] = {  # what a model card says its input is
    "area": "the `colorize_depth` render letterboxed to 4:3 with black (a 640×480 view is not padded) "
    "and resized (INTER_AREA)",
    "nearest": "the `colorize_depth` render letterboxed to 4:3 with black (a 640×480 view is not "
    "padded) and resized (INTER_NEAREST)",
    "depth_mean": "the depth image letterboxed to 4:3 with no data (a 640×480 view is not padded), its "
    "depth and validity averaged over k×k blocks (2×2 at 640×480) and resized bilinearly, each pixel "
    "given the `colorize_depth` colour of its mean valid depth, darkened by its valid share (training "
    "takes its renders back to depth, `depth_from_render`)",
}
_INTERPOLATION = {"area": cv2.INTER_AREA, "nearest": cv2.INTER_NEAREST}
_INDEX_PER_M = 255.0 / (RENDER_FAR_M - RENDER_NEAR_M)  # colour indices per metre of depth
_FAR_HELD_M = RENDER_FAR_M - 0.25 / _INDEX_PER_M


@dataclass(frozen=True)
class Letterbox:
    """A view of ``width_px``×``height_px`` placed at (``pad_left_px``, ``pad_top_px``) in a frame of
    ``frame_width_px``×``frame_height_px`` that has the training aspect ratio."""

    width_px: int
    height_px: int
    pad_left_px: int
    pad_top_px: int
    frame_width_px: int
    frame_height_px: int

    @property
    def padded(self) -> bool:
        return (self.frame_width_px, self.frame_height_px) != (self.width_px, self.height_px)

    def boxes_from_input(self, boxes: NDArray[np.float32], size_px: int) -> NDArray[np.float32]:
        """(N, 4) x0, y0, x1, y1 boxes in input pixels as boxes in the view's pixels, clipped to it."""
        scale, shift, limit = _box_maps(self, size_px)
        out = boxes * scale
        if self.padded:
            out = out - shift
        return np.asarray(np.clip(out, 0.0, limit, out=out), np.float32)

    def boxes_to_input(self, boxes: NDArray[np.float32], size_px: int) -> NDArray[np.float32]:
        """(N, 4) x0, y0, x1, y1 boxes in the view's pixels as boxes in input pixels."""
        shifted = boxes + np.array([self.pad_left_px, self.pad_top_px] * 2, np.float32)
        scale = np.float32(size_px) / np.array(
            [self.frame_width_px, self.frame_height_px, self.frame_width_px, self.frame_height_px],
            dtype=np.float32,
        )
        return (shifted * scale).astype(np.float32)


@functools.lru_cache(maxsize=64)
def _box_maps(
    lb: Letterbox, size_px: int
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """`Letterbox.boxes_from_input`'s x0, y0, x1, y1 tables: input pixels to frame pixels, the padding
    taken off, and the view's size to clip to (worked out once per letterbox)."""
    fw, fh = lb.frame_width_px, lb.frame_height_px
    scale = np.array([fw, fh, fw, fh], dtype=np.float32) / np.float32(size_px)
    shift = np.array([lb.pad_left_px, lb.pad_top_px] * 2, np.float32)
    limit = np.array([lb.width_px, lb.height_px] * 2, np.float32)
    for table in (scale, shift, limit):
        table.flags.writeable = False
    return scale, shift, limit


@functools.lru_cache(maxsize=64)  # a station's views all have one size: the frame is worked out once
def letterbox_for(width_px: int, height_px: int, aspect: tuple[int, int] = TRAINING_ASPECT) -> Letterbox:
    """Where a ``width_px``×``height_px`` view sits, centred, in the smallest frame of the ``aspect``
    ratio (width, height) that holds it.  A view within `ASPECT_TOLERANCE` of that ratio (640×480,
    320×240, 1280×960) fills its frame: it is resized as it is, as before letterboxing."""
    aw, ah = aspect
    if abs(width_px * ah - height_px * aw) <= ASPECT_TOLERANCE * aw * height_px:
        frame_w, frame_h = width_px, height_px
    elif width_px * ah > height_px * aw:  # wider than the training views: pad above and below
        frame_w, frame_h = width_px, round(width_px * ah / aw)
    else:  # narrower: pad left and right
        frame_w, frame_h = round(height_px * aw / ah), height_px
    return Letterbox(
        width_px=width_px,
        height_px=height_px,
        pad_left_px=(frame_w - width_px) // 2,
        pad_top_px=(frame_h - height_px) // 2,
        frame_width_px=frame_w,
        frame_height_px=frame_h,
    )


def check_resize(resize: str) -> Resize:
    """``resize`` as a `Resize`, or ValueError naming the ones there are."""
    for r in RESIZES:
        if resize == r:
            return r
    raise ValueError(f"input resize {resize!r} is not one of {', '.join(RESIZES)}")


def _pad_to_frame(image: NDArray[Any], lb: Letterbox) -> NDArray[Any]:
    """An image padded with zeros (black, no data) to its letterbox frame (itself when not padded)."""
    if not lb.padded:
        return image
    return np.asarray(
        cv2.copyMakeBorder(
            image,
            lb.pad_top_px,
            lb.frame_height_px - lb.height_px - lb.pad_top_px,
            lb.pad_left_px,
            lb.frame_width_px - lb.width_px - lb.pad_left_px,
            cv2.BORDER_CONSTANT,
            value=0,
        )
    )


def _letterboxed(image: NDArray[Any], size_px: int, aspect: tuple[int, int], resize: Resize) -> NDArray[Any]:
    """An image (H×W render or depth) padded with zeros (black, no data) to the ``aspect`` ratio and
    plain-resized to S×S by ``resize`` (``"area"`` or ``"nearest"``)."""
    frame = _pad_to_frame(image, letterbox_for(image.shape[1], image.shape[0], aspect))
    return np.asarray(cv2.resize(frame, (size_px, size_px), interpolation=_INTERPOLATION[resize]))


def letterbox_rgb(
    rgb: NDArray[np.uint8],
    size_px: int = INPUT_SIZE_PX,
    aspect: tuple[int, int] = TRAINING_ASPECT,
    resize: Resize = INPUT_RESIZE,
) -> NDArray[np.uint8]:
    """An H×W×3 render as the network's S×S×3 RGB input in bytes: for ``"area"`` and ``"nearest"``
    padded with black to the ``aspect`` ratio and plain-resized; for ``"depth_mean"`` taken back to
    depth and made as from a depth image (`depth_to_input`), each value rounded to a byte."""
    if check_resize(resize) == "depth_mean":
        x = depth_to_input(depth_from_render(rgb), size_px, aspect, "depth_mean")[0]
        return np.asarray(np.rint(x.transpose(1, 2, 0) * np.float32(255.0)), np.uint8)
    return np.asarray(_letterboxed(rgb, size_px, aspect, resize), np.uint8)


def rgb_to_input(
    rgb: NDArray[np.uint8],
    size_px: int = INPUT_SIZE_PX,
    aspect: tuple[int, int] = TRAINING_ASPECT,
    resize: Resize = INPUT_RESIZE,
) -> NDArray[np.float32]:
    """The square network input for an H×W×3 RGB render, as 1×3×S×S in 0..1: `letterbox_rgb` scaled,
    or for ``"depth_mean"`` the input of the render's depth (`depth_from_render`, `depth_to_input`)."""
    if check_resize(resize) == "depth_mean":
        return depth_to_input(depth_from_render(rgb), size_px, aspect, "depth_mean")
    return _to_tensor(letterbox_rgb(rgb, size_px, aspect, resize), reverse_channels=False)


def _jet_keys() -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The render's 256 colours as sorted 24-bit RGB keys, and each key's colour index."""
    bgr = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(1, 256), cv2.COLORMAP_JET)[0]
    keys = (bgr[:, 2].astype(np.int64) << 16) | (bgr[:, 1].astype(np.int64) << 8) | bgr[:, 0]
    order = np.argsort(keys)
    return keys[order], order.astype(np.int64)


def depth_from_render(rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
    """The depth an H×W×3 RGB render (`colorize_depth`) shows: each colour's index taken back to the
    middle of the depth bin it stands for (near and far clipped as the render clips them), black as
    no data (0).  A colour the render does not use (a drawing over it, a lossy file) takes the
    nearest of its colours."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"render must be H×W×3 uint8, got {rgb.shape} {rgb.dtype}")
    keys, index_of = _JET_KEYS
    px = (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) | rgb[..., 2]
    colours, inverse = np.unique(px, return_inverse=True)
    at = np.clip(np.searchsorted(keys, colours), 0, len(keys) - 1)
    index = index_of[at]
    other = keys[at] != colours
    if other.any():  # nearest render colour, in RGB
        rgb_of = np.stack([(colours[other] >> s) & 255 for s in (16, 8, 0)], axis=1)[:, None, :]
        jet = np.stack([(keys >> s) & 255 for s in (16, 8, 0)], axis=1)[None, :, :]
        index[other] = index_of[np.argmin(((rgb_of - jet) ** 2).sum(axis=2), axis=1)]
    depth_of = (RENDER_FAR_M - (index + 0.5) / _INDEX_PER_M).astype(np.float32)
    depth_of[colours == 0] = 0.0  # black: no data
    return depth_of[inverse.reshape(px.shape)]


_JET_KEYS = _jet_keys()


def _to_tensor(image: NDArray[np.uint8], *, reverse_channels: bool) -> NDArray[np.float32]:
    """S×S×3 uint8 as the 1×3×S×S float input in 0..1, made contiguous in the one conversion."""
    hwc = image[:, :, ::-1] if reverse_channels else image
    chw = hwc.transpose(2, 0, 1).astype(np.float32, order="C")
    chw *= np.float32(1.0 / 255.0)
    return chw[None]


def _jet_lut() -> NDArray[np.float32]:
    """The render's colours as the network sees them: (3, 257) RGB in 0..1 per colour index, the last
    column black (no data); each value is the render's byte times 1/255, as `_to_tensor` makes it."""
    bgr = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(1, 256), cv2.COLORMAP_JET)[0]
    lut = np.zeros((3, 257), np.float32)
    lut[:, :256] = bgr[:, ::-1].T.astype(np.float32)
    lut *= np.float32(1.0 / 255.0)
    return lut


_LUT = _jet_lut()


def _coloured_input(depth: NDArray[np.floating]) -> NDArray[np.float32]:
    """An S×S depth image as the 1×3×S×S input of its render: `colorize_depth`'s colour index, computed
    as it computes it, looked up per channel (no data: black)."""
    scaled = np.subtract(RENDER_FAR_M, depth)
    np.divide(scaled, RENDER_FAR_M - RENDER_NEAR_M, out=scaled)
    np.clip(scaled, 0.0, 1.0, out=scaled)
    np.multiply(scaled, 255.0, out=scaled)
    index = scaled.astype(np.uint16)
    index[depth <= 0] = 256
    out = np.empty((1, 3, *depth.shape), np.float32)
    for c in range(3):
        np.take(_LUT[c], index, out=out[0, c])
    return out


class NonFiniteDepthError(ValueError):
    """A depth image given to `depth_to_input` holds NaN or an infinity."""


def _finite(image: NDArray[np.floating]) -> bool:
    # NaN carries through min and max, and an infinity is one of them: two reductions, no mask.
    return not image.size or (math.isfinite(float(image.min())) and math.isfinite(float(image.max())))


def _check_finite(depth: NDArray[np.floating]) -> None:
    if not _finite(depth):
        raise NonFiniteDepthError("depth image contains NaN or infinite values; use 0 for no data")


@functools.lru_cache(maxsize=8)
def _block_share_lut(k: int) -> NDArray[np.float32] | None:
    """For k×k blocks: the valid share that the float path (1.0 per valid pixel, area-averaged) gives a
    block, indexed by the byte the area average of the same block in bytes (255 per valid pixel)
    gives; None if two counts share a byte (then the float path is taken).  Both come from OpenCV's
    own area averages of one block with n valid pixels, n = 0..k²: the pixels' sum does not depend on
    where they are."""
    lut = np.zeros((1, 256), np.float32)
    seen: set[int] = set()
    for n in range(k * k + 1):
        block = np.zeros((k, k), np.uint8)
        block.flat[:n] = 255
        byte = int(cv2.resize(block, (1, 1), interpolation=cv2.INTER_AREA)[0, 0])
        if byte in seen:
            return None
        seen.add(byte)
        ones = (block > 0).astype(np.float32)
        lut[0, byte] = cv2.resize(ones, (1, 1), interpolation=cv2.INTER_AREA)[0, 0]
    return lut


def _block_means(frame: NDArray[np.float32], k: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The frame's depth and its valid share averaged over k×k blocks (OpenCV's area resize).

    When k divides the frame, the share is averaged in bytes: the valid mask is made as bytes (a
    quarter of the float mask's memory, over the full frame) and each block's byte is mapped back to
    the float share the float mask gives it (`_block_share_lut`): the same values."""
    h, w = frame.shape
    blocks = (max(1, round(w / k)), max(1, round(h / k)))
    depth = np.asarray(cv2.resize(frame, blocks, interpolation=cv2.INTER_AREA), np.float32)
    lut = _block_share_lut(k) if w % k == 0 and h % k == 0 else None
    if lut is not None:
        valid = cv2.compare(frame, 0.0, cv2.CMP_GT)  # type: ignore[call-overload]  # 255 where data
        share = cv2.LUT(cv2.resize(valid, blocks, interpolation=cv2.INTER_AREA), lut)
    else:
        _, valid_f = cv2.threshold(frame, 0.0, 1.0, cv2.THRESH_BINARY)
        share = cv2.resize(valid_f, blocks, interpolation=cv2.INTER_AREA)
    return depth, np.asarray(share, np.float32)


def _depth_mean_input(
    depth_m: NDArray[np.floating], size_px: int, aspect: tuple[int, int]
) -> NDArray[np.float32]:
    """The ``"depth_mean"`` input (module docstring): depth and validity averaged over k×k blocks and
    resized bilinearly, each pixel coloured by its mean valid depth and scaled by its valid share.

    A depth image with NaN or an infinity is refused (`NonFiniteDepthError`).  The blocks' averages
    carry them, so the check reads the blocks, a k²-th of the frame, and the frame only when a
    block is not finite (a sum of huge finite depths can overflow)."""
    depth = np.ascontiguousarray(depth_m, np.float32)
    frame = _pad_to_frame(depth, letterbox_for(depth.shape[1], depth.shape[0], aspect))
    k = max(1, round(frame.shape[1] / size_px))
    if k > 1:  # an exact division takes OpenCV's integer path
        frame, valid = _block_means(frame, k)
        if not _finite(frame):
            _check_finite(depth)
    else:
        _check_finite(frame)
        valid = np.asarray(cv2.threshold(frame, 0.0, 1.0, cv2.THRESH_BINARY)[1], np.float32)
    square = (size_px, size_px)
    depth_sum = cv2.resize(frame, square, interpolation=cv2.INTER_LINEAR)
    share = cv2.resize(valid, square, interpolation=cv2.INTER_LINEAR)
    # The render's index, 255·clip((far - d) / (far - near), 0, 1) truncated, as x - 0.5 rounded and
    # saturated; the depth is held a quarter index short of far, so that no -0.5 rounds up to 1.  The
    # bilinear weights can leave a share far below a pixel's: the mean is taken over 1e-6 at least.
    mean = cv2.min(cv2.divide(depth_sum, cv2.max(share, 1e-6)), _FAR_HELD_M)  # no data: 0 / 1e-6
    index = cv2.convertScaleAbs(mean, alpha=-_INDEX_PER_M, beta=RENDER_FAR_M * _INDEX_PER_M - 0.5)
    out = np.empty((1, 3, size_px, size_px), np.float32)
    for c in range(3):
        cv2.LUT(index, _CHANNEL_LUTS[c], dst=out[0, c])
    np.multiply(out[0], share, out=out[0])  # each channel by the share: one call
    return out


_CHANNEL_LUTS = tuple(np.ascontiguousarray(_LUT[c, :256].reshape(1, 256)) for c in range(3))


def depth_to_input(
    depth_m: NDArray[np.floating],
    size_px: int = INPUT_SIZE_PX,
    aspect: tuple[int, int] = TRAINING_ASPECT,
    resize: Resize = INPUT_RESIZE,
) -> NDArray[np.float32]:
    """The detector's input for a depth image, as 1×3×S×S float in 0..1.

    ``"area"`` and ``"nearest"``: value for value `rgb_to_input(colorize_depth(d), resize=resize)`,
    the station's colour render letterboxed.  ``"nearest"``: the depth is letterboxed and resized
    (picking pixels commutes with colouring them), and only the S×S input is coloured.  ``"area"``:
    rendered in BGR and letterboxed and resized as it is, the channels reversed on the small image
    (padding and area resizing treat each channel alike), without a full-size copy.
    ``"depth_mean"``: averaged in depth (module docstring).

    A depth image with NaN or an infinity is refused with `NonFiniteDepthError` (a ValueError)."""
    resize = check_resize(resize)
    if resize == "depth_mean":
        return _depth_mean_input(depth_m, size_px, aspect)
    _check_finite(depth_m)
    if resize == "nearest":
        depth = depth_m if depth_m.dtype in (np.float32, np.float64) else depth_m.astype(np.float32)
        return _coloured_input(_letterboxed(depth, size_px, aspect, "nearest"))
    rendered = colorize_depth_bgr(depth_m, RENDER_NEAR_M, RENDER_FAR_M)
    return _to_tensor(letterbox_rgb(rendered, size_px, aspect, "area"), reverse_channels=True)
