"""The snapshot's labels: light text with a dark outline that surrounds it, at any length."""

from __future__ import annotations

import cv2
import numpy as np

from edge.vision.snapshot import FONT, draw_label

LONG = "L 412.3 mm   W 300.1 mm   H 211.9 mm   V 26.21 l   yaw +3.5 deg"


def _render(text: str, scale: float = 0.6, grey: int = 128) -> np.ndarray:
    img = np.full((60, 640, 3), grey, np.uint8)  # mid grey: both the text and its outline show
    draw_label(img, text, (10, 35), scale)
    return img[:, :, 1].astype(int)


def _label(text: str, scale: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    g = _render(text, scale)
    return g > 200, g < 60  # text pixels, outline pixels


def test_the_outline_surrounds_the_text_along_the_whole_string() -> None:
    text, outline = _label(LONG)
    assert text.sum() > 500
    ys, xs = np.nonzero(text)
    oys, oxs = np.nonzero(outline)
    # Same origin: the outline reaches past the text by about its width on every side, at both
    # ends of a long string (a thicker second putText drifts 8+ px to the right by the end).
    assert 1 <= xs.min() - oxs.min() <= 3 and 1 <= oxs.max() - xs.max() <= 3
    assert 1 <= ys.min() - oys.min() <= 3 and 1 <= oys.max() - ys.max() <= 3
    # No text pixel touches the untouched background: each neighbour is text, outline or a blend.
    # (untouched: the background on two greys; a blended pixel may equal one of them by chance)
    untouched = (_render(LONG) == 128) & (_render(LONG, grey=90) == 90)
    grown = cv2.dilate(text.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert not (grown & untouched).any()


def test_the_text_is_where_opencv_puts_thin_text() -> None:
    text, _ = _label("fused cloud, top view")
    ref = np.zeros((60, 640), np.uint8)
    cv2.putText(ref, "fused cloud, top view", (10, 35), FONT, 0.6, 255, 1, cv2.LINE_AA)
    ry, rx = np.nonzero(ref > 200)
    ys, xs = np.nonzero(text)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (rx.min(), rx.max(), ry.min(), ry.max())


def test_a_label_off_the_picture_or_at_its_edge_is_clipped_not_an_error() -> None:
    img = np.zeros((30, 100, 3), np.uint8)
    draw_label(img, "far away", (500, 500))
    assert not img.any()
    draw_label(img, "edge", (0, 8))  # partly above the top: drawn where it fits
    assert img.any()
