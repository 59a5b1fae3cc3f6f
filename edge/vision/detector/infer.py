"""Run the bag detector with ONNX Runtime and decode its output in numpy.  No torch here.

The ONNX file carries what decoding needs in its metadata (classes, anchors, strides, input and
image size), written by `edge.vision.detector.export`; a file without it, with the wrong input
shape or outputs that do not match it is refused at load with an error naming the file.

A model comes as two graphs of the same weights: the plain file, and beside it ``NAME.nchwc.onnx``,
rewritten for ONNX Runtime's blocked-channel (NCHWc) kernels (`edge.vision.detector.nchwc`).
``graph = "auto"`` runs the NCHWc graph on x86-64, where ONNX Runtime has those kernels, and the
plain one elsewhere (its aarch64 builds leave them out by default, and there the rewrite's extra
multiply-adds on zeros make it the slower of the two).
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import threading
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from edge.errors import EdgeError
from edge.log import get_logger
from edge.vision.capture import Intrinsics
from edge.vision.config import DetectorGraph
from edge.vision.detector.spec import Letterbox, depth_to_input, letterbox_for, rgb_to_input
from edge.vision.frames import PixelBox
from edge.vision.pose import Mat4

log = get_logger("vision.detector")

DEFAULT_MODEL_NAME = "bag_yolofastestv2.onnx"
METADATA_KEY = "edge_detector"
SOURCE_KEY = "edge_detector_plain_sha256"  # in an NCHWc graph: the plain file it was built with
GRAPH_CHOICES: tuple[str, ...] = get_args(DetectorGraph)
BLOCKED_KERNEL_MACHINES = frozenset({"x86_64", "amd64"})


class DetectorModelError(EdgeError, RuntimeError):
    """The detector's model file is missing, corrupt or does not match what inference expects."""


class DetectorInputError(EdgeError, ValueError):
    """A depth image handed to the detector is unusable."""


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
            }
        )

    @classmethod
    def from_json(cls, text: str, where: str) -> ModelSpec:
        try:
            raw = json.loads(text)
            classes = tuple(str(c) for c in raw["classes"])
            strides = tuple(int(s) for s in raw["strides"])
            anchors = np.asarray(raw["anchors_px"], dtype=np.float32)
            spec = cls(
                classes=classes,
                input_size_px=int(raw["input_size_px"]),
                strides=strides,
                anchors_px=anchors,
                image_width_px=int(raw["image_width_px"]),
                image_height_px=int(raw["image_height_px"]),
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


def _decode_level(
    out: NDArray[np.float32], anchors_px: NDArray[np.float32], stride: int, num_classes: int
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int64]]:
    """Boxes (x0, y0, x1, y1 in input px), scores and class ids of every anchor of one level.

    ``out`` is one activated NHWC map (H, W, 4·A + A + C): per anchor tx, ty, tw, th in 0..1, then
    A objectness values, then C class probabilities shared by the cell's anchors.
    """
    h, w, _ = out.shape
    a = anchors_px.shape[0]
    reg = out[:, :, : 4 * a].reshape(h, w, a, 4)
    obj = out[:, :, 4 * a : 5 * a]
    cls = out[:, :, 5 * a : 5 * a + num_classes]
    gy, gx = np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")
    cx = (reg[..., 0] * 2.0 - 0.5 + gx[..., None]) * stride
    cy = (reg[..., 1] * 2.0 - 0.5 + gy[..., None]) * stride
    bw = (reg[..., 2] * 2.0) ** 2 * anchors_px[:, 0]
    bh = (reg[..., 3] * 2.0) ** 2 * anchors_px[:, 1]
    class_id = np.argmax(cls, axis=-1)
    class_prob = np.take_along_axis(cls, class_id[..., None], axis=-1)
    scores = obj * class_prob  # (h, w, a)
    boxes = np.stack((cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2), axis=-1)
    ids = np.broadcast_to(class_id[..., None], (h, w, a))
    return (
        boxes.reshape(-1, 4).astype(np.float32),
        scores.reshape(-1).astype(np.float32),
        ids.reshape(-1).astype(np.int64),
    )


def decode_outputs(
    outputs: list[NDArray[np.float32]], spec: ModelSpec
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int64]]:
    """Decode every level's map (batch 1, any order: matched to strides by grid size) into candidates."""
    by_grid: dict[int, NDArray[np.float32]] = {}
    for out in outputs:
        arr = out[0] if out.ndim == 4 else out
        by_grid[int(arr.shape[0])] = arr
    all_boxes, all_scores, all_ids = [], [], []
    for level, stride in enumerate(spec.strides):
        grid = spec.input_size_px // stride
        if grid not in by_grid:
            raise DetectorModelError(f"no output with a {grid}×{grid} grid for stride {stride}")
        b, s, i = _decode_level(by_grid[grid], spec.anchors_px[level], stride, len(spec.classes))
        all_boxes.append(b)
        all_scores.append(s)
        all_ids.append(i)
    return (
        np.concatenate(all_boxes).astype(np.float32),
        np.concatenate(all_scores).astype(np.float32),
        np.concatenate(all_ids),
    )


def box_iou(box: NDArray[np.floating], boxes: NDArray[np.floating]) -> NDArray[np.float64]:
    """IoU of one x0,y0,x1,y1 box against an (N, 4) array of them."""
    ix0 = np.maximum(box[0], boxes[:, 0])
    iy0 = np.maximum(box[1], boxes[:, 1])
    ix1 = np.minimum(box[2], boxes[:, 2])
    iy1 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0).astype(np.float64)


def nms(
    boxes: NDArray[np.floating],
    scores: NDArray[np.floating],
    class_ids: NDArray[np.integer],
    iou_threshold: float,
) -> NDArray[np.int64]:
    """Class-aware greedy non-maximum suppression; indices of the kept boxes, best score first."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        same = class_ids[rest] == class_ids[i]
        overlap = box_iou(boxes[i], boxes[rest]) > iou_threshold
        order = rest[~(same & overlap)]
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
    boxes, scores, ids = decode_outputs(outputs, spec)
    mask = scores >= score_threshold
    boxes, scores, ids = boxes[mask], scores[mask], ids[mask]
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


_SESSIONS: dict[tuple[str, int, int, int], Any] = {}
_SESSIONS_LOCK = threading.Lock()


def _open_session(path: Path, threads: int) -> Any:
    """One ONNX Runtime session per model file and thread count in this process."""
    import onnxruntime as ort

    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size, threads)  # a rewritten file gets a new session
    with _SESSIONS_LOCK:
        if key in _SESSIONS:
            return _SESSIONS[key]
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        try:
            session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # ORT raises its own untyped errors for unreadable graphs
            first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DetectorModelError(f"{path}: not a loadable ONNX model ({first_line})") from None
        _SESSIONS[key] = session
        return session


def nchwc_path(model_path: Path) -> Path:
    """Where the NCHWc graph of the model in ``model_path`` lives: ``NAME.nchwc.onnx`` beside it."""
    return model_path.with_name(f"{model_path.stem}.nchwc.onnx")


def blocked_kernels_expected() -> bool:
    """Whether ONNX Runtime on this machine runs NCHWc convolutions (its x86-64 builds do)."""
    return platform.machine().lower() in BLOCKED_KERNEL_MACHINES


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def resolve_graph(model_path: Path, graph: str) -> tuple[Path, Literal["plain", "nchwc"]]:
    """The file to run for ``graph`` and which graph it is; a missing or stale NCHWc file is named."""
    if graph not in GRAPH_CHOICES:
        raise DetectorModelError(f"detector graph must be one of {', '.join(GRAPH_CHOICES)}, got {graph!r}")
    blocked = nchwc_path(model_path)
    if graph == "plain" or (graph == "auto" and not (blocked_kernels_expected() and blocked.is_file())):
        return model_path, "plain"
    if not blocked.is_file():
        raise DetectorModelError(
            f'{blocked}: NCHWc graph not found (graph = "nchwc" runs the file `edge train detector` '
            f'writes beside {model_path.name}; set graph = "plain" or "auto")'
        )
    return blocked, "nchwc"


def default_model_path() -> Path:
    """The model shipped inside the package."""
    return Path(str(resources.files("edge.vision.detector").joinpath("models", DEFAULT_MODEL_NAME)))


class DetectorROI:
    """The neural region-of-interest stage: depth image in, bag boxes in image pixels out.

    Also satisfies `edge.vision.frames.RoiStage` (``name`` and ``boxes``), so the pipeline can use it
    in place of the geometric ROI.
    """

    name = "detector"

    def __init__(
        self,
        model_path: str | Path | None = None,
        *,
        threads: int = 1,
        score_threshold: float = 0.3,
        nms_iou: float = 0.45,
        graph: str = "auto",
    ) -> None:
        if not 1 <= threads <= 64:
            raise DetectorModelError(f"detector threads must be 1..64, got {threads}")
        if not 0.0 < score_threshold < 1.0:
            raise DetectorModelError(f"detector score_threshold must be in (0, 1), got {score_threshold}")
        if not 0.0 < nms_iou <= 1.0:
            raise DetectorModelError(f"detector nms_iou must be in (0, 1], got {nms_iou}")
        path = Path(model_path) if model_path is not None else default_model_path()
        if not path.is_file():
            raise DetectorModelError(f"{path}: detector model file not found")
        self.model_path = path
        self.graph_path, self.graph = resolve_graph(path, graph)
        self.threads = threads
        self.score_threshold = score_threshold
        self.nms_iou = nms_iou
        self._session = _open_session(self.graph_path, threads)
        self.spec = self._read_spec()
        self._input_name = self._check_io()
        log.info(
            "detector_loaded",
            model=str(path),
            graph=self.graph,
            threads=threads,
            classes=list(self.spec.classes),
        )

    def _read_spec(self) -> ModelSpec:
        meta = self._session.get_modelmeta().custom_metadata_map
        if METADATA_KEY not in meta:
            raise DetectorModelError(
                f"{self.graph_path}: no {METADATA_KEY!r} metadata (classes, anchors); "
                "export the model with `edge train detector`"
            )
        if self.graph == "nchwc" and meta.get(SOURCE_KEY) != _sha256(self.model_path):
            raise DetectorModelError(
                f"{self.graph_path}: NCHWc graph was not built from {self.model_path} (its "
                f"{SOURCE_KEY!r} does not match that file); copy both files of one export, "
                'or set graph = "plain"'
            )
        return ModelSpec.from_json(meta[METADATA_KEY], str(self.graph_path))

    def _check_io(self) -> str:
        inputs = self._session.get_inputs()
        size = self.spec.input_size_px
        if len(inputs) != 1:
            raise DetectorModelError(f"{self.graph_path}: expected one input, the model has {len(inputs)}")
        shape = list(inputs[0].shape)
        fixed = [d if isinstance(d, int) else None for d in shape]
        if len(shape) != 4 or fixed[1:] != [3, size, size] or fixed[0] not in (1, None):
            raise DetectorModelError(
                f"{self.graph_path}: input {inputs[0].name!r} has shape {shape}, "
                f"expected [1, 3, {size}, {size}]"
            )
        grids = sorted(size // s for s in self.spec.strides)
        want_ch = self.spec.output_channels()
        got: list[int] = []
        for out in self._session.get_outputs():
            dims = list(out.shape)
            if len(dims) == 4 and isinstance(dims[1], int) and dims[1] == dims[2] and dims[3] == want_ch:
                got.append(dims[1])
        if sorted(got) != grids:
            shapes = [list(o.shape) for o in self._session.get_outputs()]
            raise DetectorModelError(
                f"{self.graph_path}: outputs {shapes} do not match grids {grids} with {want_ch} channels each"
            )
        return str(inputs[0].name)

    def check_resolution(self, width_px: int, height_px: int) -> None:
        """Refuse depth images too small for the model, naming both resolutions.

        Any aspect ratio is taken: a view of another ratio than the training views' (848×480,
        1280×720) is letterboxed to it (`edge.vision.detector.spec`), so no bag is stretched.  A view
        whose letterboxed frame is under a quarter of the training views' size has lost the detail the
        boxes need.
        """
        tw, th = self.spec.image_width_px, self.spec.image_height_px
        frame = letterbox_for(width_px, height_px, self.spec.training_aspect)
        if width_px < 1 or height_px < 1 or frame.frame_width_px * 4 < tw:
            g = math.gcd(tw, th)
            raise DetectorInputError(
                f"depth image is {width_px}×{height_px}; the detector {self.model_path.name} was trained on "
                f"{tw}×{th} views and takes views of {tw // 4}×{th // 4} or more, another aspect ratio "
                f"padded to {tw // g}:{th // g} first "
                f'(set the camera to {tw}×{th}, or vision.roi = "geometric")'
            )

    def _check_depth(self, depth_m: Any) -> NDArray[np.floating]:
        if not isinstance(depth_m, np.ndarray):
            raise DetectorInputError(f"depth image must be a numpy array, got {type(depth_m).__name__}")
        if depth_m.ndim != 2:
            raise DetectorInputError(f"depth image must be 2-D (H, W), got shape {depth_m.shape}")
        self.check_resolution(depth_m.shape[1], depth_m.shape[0])
        if not np.issubdtype(depth_m.dtype, np.floating):
            raise DetectorInputError(
                f"depth image has dtype {depth_m.dtype}; the detector expects float metres (0 = no data)"
            )
        if not np.all(np.isfinite(depth_m)):
            raise DetectorInputError("depth image contains NaN or infinite values; use 0 for no data")
        return depth_m

    def run_raw(self, tensor: NDArray[np.float32]) -> list[NDArray[np.float32]]:
        """The model's activated output maps for one prepared 1×3×S×S input."""
        return [np.asarray(o) for o in self._session.run(None, {self._input_name: tensor})]

    def detect(self, depth_m: NDArray[np.floating]) -> list[Detection]:
        """Every bag box in a depth image (metres, 0 = no data, any aspect ratio), best score first."""
        depth = self._check_depth(depth_m)
        outputs = self.run_raw(depth_to_input(depth, self.spec.input_size_px, self.spec.training_aspect))
        return postprocess(outputs, self.spec, depth.shape[:2], self.score_threshold, self.nms_iou)

    def detect_rgb(self, rgb: NDArray[np.uint8]) -> list[Detection]:
        """Every bag box in an already colour-rendered image (H×W×3 RGB), best score first."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise DetectorInputError(f"rendered image must be H×W×3 uint8, got {rgb.shape} {rgb.dtype}")
        outputs = self.run_raw(rgb_to_input(rgb, self.spec.input_size_px, self.spec.training_aspect))
        return postprocess(
            outputs, self.spec, (rgb.shape[0], rgb.shape[1]), self.score_threshold, self.nms_iou
        )

    def boxes(self, depth_m: NDArray[np.float32], intr: Intrinsics, camera_to_world: Mat4) -> list[PixelBox]:
        """The `RoiStage` view of `detect`: every detection as an integer pixel box, rounded outward.

        Both classes are returned (``label`` says which); deciding that a `bag_partial` or a missing
        bag rejects the capture is the pipeline's policy, not the detector's.
        """
        if depth_m.shape != (intr.height, intr.width):
            raise DetectorInputError(
                f"depth image has shape {depth_m.shape}, the intrinsics say {(intr.height, intr.width)}"
            )
        return [
            PixelBox(
                int(np.floor(d.x0)),
                int(np.floor(d.y0)),
                int(np.ceil(d.x1)),
                int(np.ceil(d.y1)),
                label=d.label,
                score=d.score,
            )
            for d in self.detect(depth_m)
        ]


def load_default_detector(threads: int = 1, graph: str = "auto") -> DetectorROI:
    """The detector shipped in the package, with default thresholds."""
    return DetectorROI(None, threads=threads, graph=graph)


def detector_from_config(section: Any) -> DetectorROI:
    """The detector a `[vision.detector]` config section describes."""
    return DetectorROI(
        section.model_path,
        threads=section.threads,
        score_threshold=section.score_threshold,
        nms_iou=section.nms_iou,
        graph=section.graph,
    )
