"""Detection quality: VOC-style average precision at an IoU threshold, and its mean over classes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from edge.vision.detector.decode import box_iou


def average_precision(recall: NDArray[np.floating], precision: NDArray[np.floating]) -> float:
    """Area under the precision envelope over recall (VOC 2010+ all-point interpolation)."""
    r = np.concatenate(([0.0], np.asarray(recall, np.float64), [1.0]))
    p = np.concatenate(([0.0], np.asarray(precision, np.float64), [0.0]))
    p = np.maximum.accumulate(p[::-1])[::-1]
    steps = np.nonzero(r[1:] != r[:-1])[0]
    return float(np.sum((r[steps + 1] - r[steps]) * p[steps + 1]))


def class_ap(
    predictions: Sequence[NDArray[np.floating]],
    truths: Sequence[NDArray[np.floating]],
    class_id: int,
    iou_threshold: float = 0.5,
) -> tuple[float, int]:
    """AP of one class and its number of true boxes.

    ``predictions[i]`` holds image i's (N, 6) rows of class, score, x0, y0, x1, y1; ``truths[i]`` its
    (M, 5) rows of class, x0, y0, x1, y1.  A prediction is a hit when it overlaps a not-yet-matched
    true box of its class by at least ``iou_threshold``, taken in descending score order.
    """
    scored: list[tuple[float, int, NDArray[np.float64]]] = []
    gt_by_image: list[NDArray[np.float64]] = []
    n_true = 0
    for i, (pred, gt) in enumerate(zip(predictions, truths, strict=True)):
        g = np.asarray(gt, np.float64).reshape(-1, 5)
        g = g[g[:, 0] == class_id, 1:]
        gt_by_image.append(g)
        n_true += len(g)
        p = np.asarray(pred, np.float64).reshape(-1, 6)
        scored.extend((float(row[1]), i, row[2:]) for row in p[p[:, 0] == class_id])
    if n_true == 0:
        return float("nan"), 0
    scored.sort(key=lambda s: -s[0])
    matched = [np.zeros(len(g), dtype=bool) for g in gt_by_image]
    hits = np.zeros(len(scored))
    for k, (_, i, box) in enumerate(scored):
        g = gt_by_image[i]
        if len(g) == 0:
            continue
        ious = box_iou(box, g)
        ious[matched[i]] = -1.0
        j = int(np.argmax(ious))
        if ious[j] >= iou_threshold:
            matched[i][j] = True
            hits[k] = 1.0
    tp = np.cumsum(hits)
    fp = np.cumsum(1.0 - hits)
    recall = tp / n_true
    precision = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    return average_precision(recall, precision), n_true


def mean_ap(
    predictions: Sequence[NDArray[np.floating]],
    truths: Sequence[NDArray[np.floating]],
    classes: Sequence[str],
    iou_threshold: float = 0.5,
) -> tuple[float, dict[str, float]]:
    """mAP over the classes that have true boxes, and each class's AP (NaN for a class with none)."""
    per_class = {name: class_ap(predictions, truths, c, iou_threshold)[0] for c, name in enumerate(classes)}
    present = [v for v in per_class.values() if not np.isnan(v)]
    return (float(np.mean(present)) if present else float("nan")), per_class
