"""k-means anchors: recovers clustered sizes, deterministic, refuses bad input."""

from __future__ import annotations

import numpy as np
import pytest

from edge.vision.detector.anchors import AnchorError, kmeans_anchors, mean_best_iou, split_levels, wh_iou


def clustered_sizes(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    centres = np.array([[20, 30], [45, 40], [70, 55], [110, 85], [160, 120], [230, 170]], np.float64)
    wh = np.concatenate([c * rng.normal(1.0, 0.03, (60, 2)) for c in centres])
    return wh, centres


def test_kmeans_recovers_the_clusters_sorted_by_area() -> None:
    wh, centres = clustered_sizes(np.random.default_rng(0))
    anchors = kmeans_anchors(wh, 6, np.random.default_rng(1))
    assert anchors.shape == (6, 2) and anchors.dtype == np.float32
    np.testing.assert_allclose(anchors, centres, rtol=0.05)
    areas = anchors[:, 0] * anchors[:, 1]
    assert np.all(np.diff(areas) > 0)
    assert mean_best_iou(wh, anchors) > 0.9


def test_kmeans_is_deterministic_for_a_seed() -> None:
    wh, _ = clustered_sizes(np.random.default_rng(2))
    a = kmeans_anchors(wh, 6, np.random.default_rng(5))
    b = kmeans_anchors(wh, 6, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)


def test_wh_iou_hand_case() -> None:
    np.testing.assert_allclose(
        wh_iou(np.array([[10.0, 10.0]]), np.array([[10.0, 10.0], [5.0, 10.0]])), [[1.0, 0.5]]
    )


def test_split_levels_gives_small_anchors_to_the_fine_stride() -> None:
    anchors = np.arange(12, dtype=np.float32).reshape(6, 2) + 1
    table = split_levels(anchors, 2)
    assert table.shape == (2, 3, 2)
    np.testing.assert_array_equal(table[0], anchors[:3])
    with pytest.raises(AnchorError, match="6 anchors do not split evenly over 4 levels"):
        split_levels(anchors, 4)


@pytest.mark.parametrize(
    ("wh", "k", "message"),
    [
        (np.ones((10, 3)), 2, r"box sizes must be an \(N, 2\) array of w, h, got shape \(10, 3\)"),
        (np.array([[1.0, -2.0], [3.0, 4.0]]), 1, "box sizes must be finite and positive"),
        (np.array([[1.0, np.nan], [3.0, 4.0]]), 1, "box sizes must be finite and positive"),
        (
            np.array([[1.0, 2.0], [1.0, 2.0], [3.0, 4.0]]),
            3,
            "need at least 3 distinct box sizes for 3 anchors, got 2",
        ),
        (np.array([[1.0, 2.0]]), 0, "need at least one anchor, got k=0"),
    ],
)
def test_bad_sizes_are_refused(wh: np.ndarray, k: int, message: str) -> None:
    with pytest.raises(AnchorError, match=message):
        kmeans_anchors(wh, k, np.random.default_rng(0))
