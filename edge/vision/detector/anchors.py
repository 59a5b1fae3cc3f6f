"""Anchor boxes from the training labels: k-means on box sizes with 1 − IoU as the distance."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from edge.errors import EdgeError


class AnchorError(EdgeError, ValueError):
    """Anchors cannot be computed from the given boxes."""


def wh_iou(wh: NDArray[np.floating], centroids: NDArray[np.floating]) -> NDArray[np.float64]:
    """IoU of (N, 2) sizes against (K, 2) sizes with the boxes sharing a centre: (N, K)."""
    inter = np.minimum(wh[:, None, 0], centroids[None, :, 0]) * np.minimum(
        wh[:, None, 1], centroids[None, :, 1]
    )
    union = wh[:, None, 0] * wh[:, None, 1] + centroids[None, :, 0] * centroids[None, :, 1] - inter
    return (inter / union).astype(np.float64)


def kmeans_anchors(
    wh_px: NDArray[np.floating], k: int, rng: np.random.Generator, iterations: int = 300
) -> NDArray[np.float32]:
    """``k`` anchor sizes (w, h) clustering ``wh_px``, sorted by area, smallest first.

    Centroids start at k-means++ picks under the IoU distance; each step moves a centroid to the
    median of its members (robust to the odd huge box), and it stops when assignments settle.
    """
    wh = np.asarray(wh_px, dtype=np.float64)
    if wh.ndim != 2 or wh.shape[1] != 2:
        raise AnchorError(f"box sizes must be an (N, 2) array of w, h, got shape {wh.shape}")
    if not np.all(np.isfinite(wh)) or np.any(wh <= 0):
        raise AnchorError("box sizes must be finite and positive")
    if k < 1:
        raise AnchorError(f"need at least one anchor, got k={k}")
    if len(np.unique(wh, axis=0)) < k:
        raise AnchorError(
            f"need at least {k} distinct box sizes for {k} anchors, got {len(np.unique(wh, axis=0))}"
        )
    centroids = np.empty((k, 2))
    centroids[0] = wh[rng.integers(len(wh))]
    for j in range(1, k):
        d = 1.0 - wh_iou(wh, centroids[:j]).max(axis=1)
        p = d**2
        centroids[j] = wh[rng.choice(len(wh), p=p / p.sum())] if p.sum() > 0 else wh[rng.integers(len(wh))]
    assign = np.full(len(wh), -1)
    for _ in range(iterations):
        new_assign = np.argmax(wh_iou(wh, centroids), axis=1)
        if np.array_equal(new_assign, assign):
            break
        assign = new_assign
        for j in range(k):
            members = wh[assign == j]
            if len(members):
                centroids[j] = np.median(members, axis=0)
    order = np.argsort(centroids[:, 0] * centroids[:, 1], kind="stable")
    return centroids[order].astype(np.float32)


def mean_best_iou(wh_px: NDArray[np.floating], anchors_px: NDArray[np.floating]) -> float:
    """How well the anchors fit: the mean over boxes of the best anchor IoU (1 = perfect)."""
    return float(wh_iou(np.asarray(wh_px, np.float64), np.asarray(anchors_px, np.float64)).max(axis=1).mean())


def split_levels(anchors_px: NDArray[np.float32], levels: int) -> NDArray[np.float32]:
    """Area-sorted anchors as a (levels, k/levels, 2) table: small anchors to the fine stride."""
    if anchors_px.shape[0] % levels:
        raise AnchorError(f"{anchors_px.shape[0]} anchors do not split evenly over {levels} levels")
    return anchors_px.reshape(levels, -1, 2)
