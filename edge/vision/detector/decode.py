"""What the bag detector's output means, in numpy: its model spec (from the ONNX metadata), the boxes
it decodes to, NMS, and the map back from the letterboxed input to the image.  No ONNX Runtime here
(`edge.vision.detector.infer` runs the model)."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from edge.errors import EdgeError
from edge.vision.detector.spec import RESIZES, Letterbox, Resize, letterbox_for

METADATA_KEY = "edge_detector"


class DetectorModelError(EdgeError, RuntimeError):
    """The detector's model file is missing, corrupt or does not match what inference expects."""


@dataclass(frozen=True)
class Detection:
    """One detected box in image pixels (x right, y down, x1/y1 exclusive edges) with its score."""

    label: str
    score: float
    x0: float
    y0: float
    x1: float
    y1: float

    def as_dict(self) -> dict[str, float | str]:
        return {
            "label": self.label,
            "score": round(self.score, 4),
            "x0": round(self.x0, 1),
            "y0": round(self.y0, 1),
            "x1": round(self.x1, 1),
            "y1": round(self.y1, 1),
        }


@dataclass(frozen=True)
class ModelSpec:
    """What decoding a model's output needs; read from the ONNX metadata."""

    classes: tuple[str, ...]
    input_size_px: int
    strides: tuple[int, ...]
    anchors_px: NDArray[np.float32]  # (levels, anchors, 2) as w, h in input pixels
    image_width_px: int
    image_height_px: int
    # How the render was resized to the input in training (`edge.vision.detector.spec`); a model whose
    # metadata does not say (before 2026-12-24) was trained on "area".
    resize: Resize = "area"

    @property
    def training_aspect(self) -> tuple[int, int]:
        """The training views' (width, height): other aspect ratios are letterboxed to it."""
        return (self.image_width_px, self.image_height_px)

    @property
    def anchors_per_level(self) -> int:
        return int(self.anchors_px.shape[1])

    def output_channels(self) -> int:
        return 5 * self.anchors_per_level + len(self.classes)

    def to_json(self) -> str:
        return json.dumps(
            {
                "classes": list(self.classes),
                "input_size_px": self.input_size_px,
                "strides": list(self.strides),
                "anchors_px": np.round(self.anchors_px.astype(np.float64), 3).tolist(),
                "image_width_px": self.image_width_px,
                "image_height_px": self.image_height_px,
                "resize": self.resize,
            }
        )

    @classmethod
    def from_json(cls, text: str, where: str) -> ModelSpec:
        try:
            raw = json.loads(text)
            classes = tuple(str(c) for c in raw["classes"])
            strides = tuple(int(s) for s in raw["strides"])
            anchors = np.asarray(raw["anchors_px"], dtype=np.float32)
            resize = raw.get("resize", "area")
            if resize not in RESIZES:
                raise ValueError(f"resize {resize!r} is not one of {', '.join(RESIZES)}")
            spec = cls(
                classes=classes,
                input_size_px=int(raw["input_size_px"]),
                strides=strides,
                anchors_px=anchors,
                image_width_px=int(raw["image_width_px"]),
                image_height_px=int(raw["image_height_px"]),
                resize=resize,
            )
        except (ValueError, KeyError, TypeError) as exc:
            raise DetectorModelError(f"{where}: metadata {METADATA_KEY!r} is malformed ({exc})") from None
        if not classes or anchors.ndim != 3 or anchors.shape[0] != len(strides) or anchors.shape[2] != 2:
            raise DetectorModelError(
                f"{where}: metadata {METADATA_KEY!r} needs one (anchors, 2) table per stride, "
                f"got anchors of shape {anchors.shape} for strides {strides}"
            )
        if np.any(anchors <= 0) or any(spec.input_size_px % s for s in strides):
            raise DetectorModelError(
                f"{where}: metadata {METADATA_KEY!r} has non-positive anchors or bad strides"
            )
        return spec


@functools.lru_cache(maxsize=8)
def _cell_tables(
    input_size_px: int, strides: tuple[int, ...]
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int64]]:
    """Per cell of every level's grid, in the order `decode_outputs` stacks them (level by level,
    row-major): its column and row in its grid (cells, 2), its level's stride (cells, 1), and its
    level."""
    gxy, stride, level = [], [], []
    for i, s in enumerate(strides):
        g = input_size_px // s
        rows, cols = np.divmod(np.arange(g * g), g)
        gxy.append(np.stack((cols, rows), axis=1).astype(np.float32))
        stride.append(np.full((g * g, 1), s, np.float32))
        level.append(np.full(g * g, i, np.int64))
    return np.concatenate(gxy), np.concatenate(stride), np.concatenate(level)


def decode_outputs(
    outputs: list[NDArray[np.float32]], spec: ModelSpec, score_threshold: float | None = None
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int64]]:
    """Decode every level's map (batch 1, any order: matched to strides by grid size) into candidates:
    every anchor's, or those scoring ``score_threshold`` or more (the others' boxes are never
    computed): boxes (x0, y0, x1, y1 in input px), scores and class ids, level by level.

    Each map is one activated NHWC map (H, W, 4·A + A + C): per anchor tx, ty, tw, th in 0..1, then
    A objectness values, then C class probabilities shared by the cell's anchors.  The levels' cells
    are decoded together, one row per cell, and each candidate's four box values are gathered at
    once: a few dozen candidates, so the calls, not the arithmetic, are the cost.
    """
    by_grid: dict[int, NDArray[np.float32]] = {}
    for out in outputs:
        arr = out[0] if out.ndim == 4 else out
        by_grid[int(arr.shape[0])] = arr
    maps = []
    for stride in spec.strides:
        grid = spec.input_size_px // stride
        if grid not in by_grid:
            raise DetectorModelError(f"no output with a {grid}×{grid} grid for stride {stride}")
        maps.append(by_grid[grid].reshape(grid * grid, -1))
    flat = np.concatenate(maps)
    a, num_classes = spec.anchors_per_level, len(spec.classes)
    cls = flat[:, 5 * a : 5 * a + num_classes]
    best = cls[:, 0]
    for c in range(1, num_classes):  # the best class's probability: a column maximum per class
        best = np.maximum(best, cls[:, c])
    scores = flat[:, 4 * a : 5 * a] * best[:, None]  # (cells, a)
    if score_threshold is None:
        cell, k = (g.ravel() for g in np.indices(scores.shape))
    else:
        cell, k = np.nonzero(scores >= score_threshold)
    gxy, stride_of, level = _cell_tables(spec.input_size_px, tuple(spec.strides))
    t = flat[:, : 4 * a].reshape(len(flat), a, 4)[cell, k]  # (n, 4): tx, ty, tw, th
    centre = (t[:, :2] * 2.0 - 0.5 + gxy[cell]) * stride_of[cell]
    size = (t[:, 2:] * 2.0) ** 2 * spec.anchors_px[level[cell], k]  # anchors: (n, 2) w, h
    boxes = np.concatenate((centre - size / 2, centre + size / 2), axis=1)
    return (
        boxes.astype(np.float32, copy=False),
        scores[cell, k].astype(np.float32, copy=False),
        np.argmax(cls[cell], axis=1).astype(np.int64),
    )


def pairwise_iou(a: NDArray[np.floating], b: NDArray[np.floating]) -> NDArray[np.floating]:
    """(M, N) IoU of every x0,y0,x1,y1 box of ``a`` (M, 4) with every one of ``b`` (N, 4), in the boxes'
    dtype; 0 where the union is empty."""
    ix0 = np.maximum(a[:, None, 0], b[:, 0])
    iy0 = np.maximum(a[:, None, 1], b[:, 1])
    ix1 = np.minimum(a[:, None, 2], b[:, 2])
    iy1 = np.minimum(a[:, None, 3], b[:, 3])
    inter = np.maximum(ix1 - ix0, 0) * np.maximum(iy1 - iy0, 0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def box_iou(box: NDArray[np.floating], boxes: NDArray[np.floating]) -> NDArray[np.float64]:
    """IoU of one x0,y0,x1,y1 box against an (N, 4) array of them."""
    return np.asarray(pairwise_iou(np.asarray(box)[None, :], boxes)[0], np.float64)


def nms(
    boxes: NDArray[np.floating],
    scores: NDArray[np.floating],
    class_ids: NDArray[np.integer],
    iou_threshold: float,
) -> NDArray[np.int64]:
    """Class-aware greedy non-maximum suppression; indices of the kept boxes, best score first.

    Every box's overlaps are computed at once (`pairwise_iou`); the greedy pass then only reads them:
    a box is kept unless a kept box of its class, scoring higher, overlaps it by more than the
    threshold."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    suppresses = (pairwise_iou(boxes, boxes) > iou_threshold) & (class_ids[:, None] == class_ids[None, :])
    suppressed = np.zeros(len(order), dtype=np.bool_)
    keep: list[int] = []
    for i in order.tolist():
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= suppresses[i]
    return np.asarray(keep, dtype=np.int64)


def postprocess(
    outputs: list[NDArray[np.float32]],
    spec: ModelSpec,
    image_shape: tuple[int, int],
    score_threshold: float,
    nms_iou: float,
    max_detections: int = 20,
    max_candidates: int = 300,
    letterbox: Letterbox | None = None,
) -> list[Detection]:
    """Decode, threshold, NMS, and map boxes from the square input back to the (H, W) image.

    The input was the image letterboxed to the model's training aspect ratio (`letterbox_for`, unless
    ``letterbox`` says otherwise): the boxes are scaled back and the padding taken off, then clipped
    to the image."""
    boxes, scores, ids = decode_outputs(outputs, spec, score_threshold)
    if scores.size == 0:
        return []
    if scores.size > max_candidates:  # bounds NMS time when a low threshold lets most anchors through
        top = np.argsort(-scores, kind="stable")[:max_candidates]
        boxes, scores, ids = boxes[top], scores[top], ids[top]
    h, w = image_shape
    if letterbox is None:
        letterbox = letterbox_for(w, h, spec.training_aspect)
    boxes = letterbox.boxes_from_input(boxes, spec.input_size_px)
    keep = nms(boxes, scores, ids, nms_iou)[:max_detections]
    return [
        Detection(
            label=spec.classes[int(ids[k])],
            score=float(scores[k]),
            x0=float(boxes[k, 0]),
            y0=float(boxes[k, 1]),
            x1=float(boxes[k, 2]),
            y1=float(boxes[k, 3]),
        )
        for k in keep
    ]
