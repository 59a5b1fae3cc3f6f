"""Decoding, NMS and mapping back to the image, against hand-computed cases (numpy only)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from edge.vision.detector.decode import (
    DetectorModelError,
    ModelSpec,
    box_iou,
    decode_outputs,
    nms,
    postprocess,
)
from edge.vision.detector.spec import Letterbox, Resize, letterbox_for, rgb_to_input

ANCHORS = np.array([[[20, 30], [40, 40], [60, 50]], [[100, 80], [150, 120], [200, 160]]], np.float32)
SPEC = ModelSpec(
    classes=("bag", "bag_partial"),
    input_size_px=352,
    strides=(16, 32),
    anchors_px=ANCHORS,
    image_width_px=640,
    image_height_px=480,
)


def empty_outputs() -> list[np.ndarray]:
    """Activated maps with every objectness 0 and neutral box values."""
    outs = []
    for grid in (22, 11):
        out = np.full((1, grid, grid, 17), 0.5, np.float32)
        out[..., 12:15] = 0.0
        outs.append(out)
    return outs


def test_decode_centre_and_size_follow_the_yolov5_formula() -> None:
    outs = empty_outputs()
    # Stride-32 map, cell (gy=5, gx=3), anchor 1 (150×120): tx=0.75, ty=0.25, tw=0.5, th=0.75.
    outs[1][0, 5, 3, 4:8] = [0.75, 0.25, 0.5, 0.75]
    outs[1][0, 5, 3, 13] = 0.9
    outs[1][0, 5, 3, 15:17] = [0.2, 0.8]
    boxes, scores, ids = decode_outputs(outs, SPEC)
    k = int(np.argmax(scores))
    cx = (0.75 * 2 - 0.5 + 3) * 32  # 128
    cy = (0.25 * 2 - 0.5 + 5) * 32  # 160
    w = (0.5 * 2) ** 2 * 150  # 150
    h = (0.75 * 2) ** 2 * 120  # 270
    np.testing.assert_allclose(boxes[k], [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], rtol=1e-6)
    assert scores[k] == pytest.approx(0.9 * 0.8)
    assert ids[k] == 1
    assert boxes.shape == ((22 * 22 + 11 * 11) * 3, 4)


def test_outputs_are_matched_by_grid_size_not_order() -> None:
    outs = empty_outputs()
    outs[0][0, 10, 10, 12] = 0.7
    a = decode_outputs(outs, SPEC)
    b = decode_outputs(outs[::-1], SPEC)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_missing_level_is_a_model_error() -> None:
    with pytest.raises(DetectorModelError, match="no output with a 11×11 grid for stride 32"):
        decode_outputs(empty_outputs()[:1], SPEC)


def test_box_iou_hand_cases() -> None:
    box = np.array([0, 0, 10, 10], np.float32)
    others = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 0, 0]], np.float32)
    np.testing.assert_allclose(box_iou(box, others), [1.0, 50 / 150, 0.0, 0.0])


def test_nms_is_class_aware() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [0, 0, 10, 10], [50, 50, 60, 60]], np.float32)
    scores = np.array([0.9, 0.8, 0.7, 0.6], np.float32)
    ids = np.array([0, 0, 1, 0])
    # Box 1 overlaps box 0 (IoU 0.82) in the same class: suppressed.  Box 2 is the other class: kept.
    np.testing.assert_array_equal(nms(boxes, scores, ids, 0.5), [0, 2, 3])
    np.testing.assert_array_equal(nms(boxes, scores, ids, 0.9), [0, 1, 2, 3])


def _greedy_nms(
    boxes: NDArray[np.float32], scores: NDArray[np.float32], ids: NDArray[np.int64], iou: float
) -> list[int]:
    """NMS as the textbook writes it: take the best, drop what it overlaps in its class, repeat."""
    order = list(np.argsort(-scores, kind="stable"))
    keep: list[int] = []
    while order:
        i = int(order.pop(0))
        keep.append(i)
        order = [j for j in order if ids[j] != ids[i] or box_iou(boxes[i], boxes[j : j + 1])[0] <= iou]
    return keep


def test_nms_keeps_what_the_textbook_greedy_keeps_on_random_crowds() -> None:
    rng = np.random.default_rng(3)
    for trial in range(300):
        n = int(rng.integers(0, 40))
        xy = rng.uniform(0, 100, (n, 2)).astype(np.float32)
        wh = rng.uniform(0, 40, (n, 2)).astype(np.float32)
        wh[: n // 5] = 0.0  # empty boxes overlap nothing
        boxes = np.concatenate([xy, xy + wh], axis=1)
        scores = np.round(rng.random(n), 1).astype(np.float32)  # ties: the first index first
        ids = rng.integers(0, 2, n)
        iou = float(rng.choice([0.3, 0.45, 0.9]))
        assert nms(boxes, scores, ids, iou).tolist() == _greedy_nms(boxes, scores, ids, iou), trial


def test_postprocess_maps_the_square_input_back_to_640x480() -> None:
    outs = empty_outputs()
    # Stride-16 cell (gy=10, gx=10), anchor 0 (20×30), tw=th=0.5: centre (168, 168), size 20×30 input px.
    outs[0][0, 10, 10, 0:4] = [0.5, 0.5, 0.5, 0.5]
    outs[0][0, 10, 10, 12] = 0.95
    outs[0][0, 10, 10, 15:17] = [0.9, 0.1]
    dets = postprocess(outs, SPEC, (480, 640), score_threshold=0.3, nms_iou=0.45)
    assert len(dets) == 1
    d = dets[0]
    assert d.label == "bag"
    assert d.score == pytest.approx(0.95 * 0.9)
    sx, sy = 640 / 352, 480 / 352
    assert (d.x0, d.y0, d.x1, d.y1) == pytest.approx(
        ((168 - 10) * sx, (168 - 15) * sy, (178) * sx, (183) * sy)
    )


def test_postprocess_clips_to_the_image_and_drops_low_scores() -> None:
    outs = empty_outputs()
    outs[1][0, 0, 0, 8:12] = [
        0.5,
        0.5,
        1.0,
        1.0,
    ]  # anchor 2 (200×160) at cell 0: w = 4·200, reaches off-image
    outs[1][0, 0, 0, 14] = 0.8
    outs[1][0, 0, 0, 15:17] = [0.0, 1.0]
    outs[0][0, 3, 3, 12] = 0.2  # below the threshold
    dets = postprocess(outs, SPEC, (480, 640), score_threshold=0.3, nms_iou=0.45)
    assert [d.label for d in dets] == ["bag_partial"]
    assert dets[0].x0 == 0.0 and dets[0].y0 == 0.0
    assert dets[0].x1 <= 640.0 and dets[0].y1 <= 480.0


def test_no_candidates_gives_no_detections() -> None:
    assert postprocess(empty_outputs(), SPEC, (480, 640), 0.3, 0.45) == []


def test_model_spec_round_trips_through_json_and_rejects_bad_tables() -> None:
    again = ModelSpec.from_json(SPEC.to_json(), "m.onnx")
    np.testing.assert_allclose(again.anchors_px, SPEC.anchors_px)
    assert again.classes == SPEC.classes and again.strides == SPEC.strides
    with pytest.raises(DetectorModelError, match=r"m.onnx: metadata 'edge_detector' is malformed"):
        ModelSpec.from_json("{not json", "m.onnx")
    bad = SPEC.to_json().replace('"strides": [16, 32]', '"strides": [16]')
    with pytest.raises(DetectorModelError, match="one \\(anchors, 2\\) table per stride"):
        ModelSpec.from_json(bad, "m.onnx")


def test_model_spec_says_how_its_input_was_resized() -> None:
    import json
    from dataclasses import replace

    nearest = replace(SPEC, resize="nearest")
    assert ModelSpec.from_json(nearest.to_json(), "m.onnx").resize == "nearest"
    raw = json.loads(nearest.to_json())
    del raw["resize"]  # a model from before 2026-12-24: trained on area-resized renders
    assert ModelSpec.from_json(json.dumps(raw), "m.onnx").resize == "area"
    raw["resize"] = "bicubic"
    with pytest.raises(DetectorModelError, match=r"m.onnx: metadata .* malformed \(resize 'bicubic'"):
        ModelSpec.from_json(json.dumps(raw), "m.onnx")


def one_box_outputs() -> list[np.ndarray]:
    """One confident `bag` at input centre (168, 168), 20×30 input px (see the 640×480 case above)."""
    outs = empty_outputs()
    outs[0][0, 10, 10, 0:4] = [0.5, 0.5, 0.5, 0.5]
    outs[0][0, 10, 10, 12] = 0.95
    outs[0][0, 10, 10, 15:17] = [0.9, 0.1]
    return outs


def test_a_16_9_view_is_letterboxed_and_its_boxes_come_back_in_its_own_pixels() -> None:
    # 848×480 sits in an 848×636 frame of 4:3, 78 rows of padding above (and below) it.
    lb = letterbox_for(848, 480)
    assert (lb.pad_left_px, lb.pad_top_px, lb.frame_width_px, lb.frame_height_px) == (0, 78, 848, 636)
    (d,) = postprocess(one_box_outputs(), SPEC, (480, 848), score_threshold=0.3, nms_iou=0.45)
    # Scaled as a 640×480 view is (its frame has the training aspect), then the padding taken off.
    sx, sy = 848 / 352, 636 / 352
    assert (d.x0, d.y0, d.x1, d.y1) == pytest.approx(
        (158 * sx, 153 * sy - 78, 178 * sx, 183 * sy - 78), abs=1e-3
    )
    # A portrait view is padded left and right instead.
    assert letterbox_for(480, 640) == Letterbox(480, 640, 186, 0, 853, 640)


@pytest.mark.parametrize("resize", ["area", "nearest"])
@pytest.mark.parametrize("size", [(640, 480), (320, 240), (1280, 960), (642, 480)])
def test_a_4_3_view_is_not_padded_and_maps_as_a_plain_resize(size: tuple[int, int], resize: Resize) -> None:
    w, h = size
    assert not letterbox_for(w, h).padded
    rgb = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
    flag = {"area": cv2.INTER_AREA, "nearest": cv2.INTER_NEAREST}[resize]
    plain = cv2.resize(rgb, (352, 352), interpolation=flag)  # the input before letterboxing
    old = plain.transpose(2, 0, 1).astype(np.float32) * np.float32(1.0 / 255.0)
    np.testing.assert_array_equal(rgb_to_input(rgb, resize=resize)[0], old)
    (d,) = postprocess(one_box_outputs(), SPEC, (h, w), score_threshold=0.3, nms_iou=0.45)
    scale = np.array([w, h, w, h], np.float32) / np.float32(352)
    expected = np.array([158, 153, 178, 183], np.float32) * scale
    assert (d.x0, d.y0, d.x1, d.y1) == tuple(float(v) for v in expected)


def test_letterboxed_input_pads_with_the_no_data_colour() -> None:
    rgb = np.full((177, 314, 3), 200, np.uint8)  # a re-gridded real cloud's size
    x = rgb_to_input(rgb, resize="area")[0]  # a grey the render never draws, resized as it is
    lb = letterbox_for(314, 177)
    top_rows = int(lb.pad_top_px * 352 / lb.frame_height_px) - 1
    assert np.all(x[:, :top_rows] == 0.0) and np.all(x[:, -top_rows:] == 0.0)
    assert np.allclose(x[:, 176], 200 / 255.0)
    boxes = np.array([[10.0, 20.0, 100.0, 150.0]], np.float32)
    back = lb.boxes_from_input(lb.boxes_to_input(boxes, 352), 352)
    np.testing.assert_allclose(back, boxes, atol=1e-3)
