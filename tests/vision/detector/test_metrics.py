"""mAP@0.5 against hand-computed precision / recall curves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.vision.detector.metrics import average_precision, class_ap, mean_ap

CLASSES = ("bag", "bag_partial")


def test_perfect_detections_score_one() -> None:
    truths = [np.array([[0, 10, 10, 50, 50]], np.float32), np.array([[1, 0, 0, 30, 40]], np.float32)]
    preds = [np.array([[0, 0.9, 10, 10, 50, 50]], np.float32), np.array([[1, 0.8, 1, 0, 30, 40]], np.float32)]
    m, per_class = mean_ap(preds, truths, CLASSES)
    assert m == 1.0 and per_class == {"bag": 1.0, "bag_partial": 1.0}


def test_hand_computed_ap_with_a_false_positive_in_the_middle() -> None:
    # Two true bags; predictions by score: hit (P 1, R .5), miss (P .5, R .5), hit (P 2/3, R 1).
    truths = [np.array([[0, 0, 0, 10, 10], [0, 100, 100, 110, 110]], np.float32)]
    preds = [
        np.array(
            [[0, 0.9, 0, 0, 10, 10], [0, 0.8, 200, 200, 210, 210], [0, 0.7, 100, 100, 110, 111]],
            np.float32,
        )
    ]
    ap, n = class_ap(preds, truths, 0)
    assert n == 2
    assert ap == pytest.approx(0.5 * 1.0 + 0.5 * (2 / 3))


def test_wrong_class_and_duplicates_do_not_count_as_hits() -> None:
    truths = [np.array([[0, 0, 0, 10, 10]], np.float32)]
    preds = [np.array([[1, 0.99, 0, 0, 10, 10], [0, 0.9, 0, 0, 10, 10], [0, 0.8, 0, 0, 10, 10]], np.float32)]
    ap_bag, _ = class_ap(preds, truths, 0)
    assert ap_bag == 1.0  # the duplicate comes after full recall and does not lower the envelope
    m, per_class = mean_ap(preds, truths, CLASSES)
    assert math.isnan(per_class["bag_partial"])  # no true partial bags: left out of the mean
    assert m == 1.0


def test_low_overlap_is_a_miss() -> None:
    truths = [np.array([[0, 0, 0, 10, 10]], np.float32)]
    preds = [np.array([[0, 0.9, 6, 0, 16, 10]], np.float32)]  # IoU 4/16
    assert class_ap(preds, truths, 0)[0] == 0.0


def test_average_precision_of_an_empty_curve_is_zero() -> None:
    assert average_precision(np.array([]), np.array([])) == 0.0


def test_predictions_and_truths_must_pair_up() -> None:
    with pytest.raises(ValueError):
        class_ap([np.zeros((0, 6))], [], 0)
