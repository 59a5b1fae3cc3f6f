"""Run the bag detector with ONNX Runtime and decode its output in numpy.  No torch here.

The ONNX file carries what decoding needs in its metadata (classes, anchors, strides, input and
image size), written by `edge.vision.detector.export`; a file without it, with the wrong input
shape or outputs that do not match it is refused at load with an error naming the file.

A model comes as two graphs of the same weights: the plain file, and beside it ``NAME.nchwc.onnx``,
rewritten for ONNX Runtime's blocked-channel (NCHWc) kernels (`edge.vision.detector.nchwc`).
``graph = "auto"`` runs the NCHWc graph on x86-64 with AVX-512, where ONNX Runtime has those
kernels and the graph was measured the faster, and the plain one elsewhere: on an AVX2-only x86-64
it was measured the slower of the two, and ONNX Runtime's aarch64 builds leave the kernels out by
default (there the rewrite's extra multiply-adds on zeros make it the slower).
"""

from __future__ import annotations

import functools
import hashlib
import math
import platform
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from edge.errors import EdgeError
from edge.log import get_logger
from edge.vision.capture import Intrinsics
from edge.vision.config import DetectorGraph
from edge.vision.detector.decode import (
    METADATA_KEY,
    Detection,
    DetectorModelError,
    ModelSpec,
    postprocess,
)
from edge.vision.detector.spec import NonFiniteDepthError, depth_to_input, letterbox_for, rgb_to_input
from edge.vision.frames import PixelBox
from edge.vision.pose import Mat4

log = get_logger("vision.detector")

DEFAULT_MODEL_NAME = "bag_yolofastestv2.onnx"
SOURCE_KEY = "edge_detector_plain_sha256"  # in an NCHWc graph: the plain file it was built with
GRAPH_CHOICES: tuple[str, ...] = get_args(DetectorGraph)
BLOCKED_KERNEL_MACHINES = frozenset({"x86_64", "amd64"})


class DetectorInputError(EdgeError, ValueError):
    """A depth image handed to the detector is unusable."""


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
        # No BFC arena: it keeps its peak for good (~12 MB in the worker after the first bag), and
        # one small graph run per bag is no faster with it (docs/benchmarks.md, issue 16).
        opts.enable_cpu_mem_arena = False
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


#: The widest vector extensions on which the NCHWc graph was measured faster than the plain one: with
#: AVX-512 2.1 against 2.6 ms (2 threads), where on an AVX2-only AMD EPYC it was the slower, 3.9
#: against 2.3 ms (2 threads) and 4.8 against 3.6 ms (1 thread) (docs/detector.md, "Two graphs of one model").
NCHWC_FASTER_WITH = frozenset({"avx512"})


def nchwc_expected_faster() -> bool:
    """Whether ``graph = "auto"`` runs the NCHWc graph: ONNX Runtime has its kernels here, and the
    CPU has the vector extension on which that graph was measured the faster one."""
    return blocked_kernels_expected() and _vector_extension() in NCHWC_FASTER_WITH


@functools.cache
def _vector_extension() -> str:
    from edge.machine import cpu_description

    return cpu_description()[1]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def resolve_graph(model_path: Path, graph: str) -> tuple[Path, Literal["plain", "nchwc"]]:
    """The file to run for ``graph`` and which graph it is; a missing or stale NCHWc file is named."""
    if graph not in GRAPH_CHOICES:
        raise DetectorModelError(f"detector graph must be one of {', '.join(GRAPH_CHOICES)}, got {graph!r}")
    blocked = nchwc_path(model_path)
    if graph == "plain" or (graph == "auto" and not (nchwc_expected_faster() and blocked.is_file())):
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
        self.last_network_ms: float | None = None  # the last `run_raw`'s ONNX Runtime call, in ms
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
        return depth_m  # NaN and infinities: `depth_to_input` refuses them as it reads the image

    def run_raw(self, tensor: NDArray[np.float32]) -> list[NDArray[np.float32]]:
        """The model's activated output maps for one prepared 1×3×S×S input.  ``last_network_ms``
        says how long ONNX Runtime took (`edge bench pipeline` tells the stage's own work by it)."""
        t0 = time.perf_counter()
        outputs = self._session.run(None, {self._input_name: tensor})
        self.last_network_ms = (time.perf_counter() - t0) * 1000.0
        return [np.asarray(o) for o in outputs]

    def detect(self, depth_m: NDArray[np.floating]) -> list[Detection]:
        """Every bag box in a depth image (metres, 0 = no data, any aspect ratio), best score first."""
        depth = self._check_depth(depth_m)
        spec = self.spec
        try:
            tensor = depth_to_input(depth, spec.input_size_px, spec.training_aspect, spec.resize)
        except NonFiniteDepthError as exc:
            raise DetectorInputError(str(exc)) from None
        outputs = self.run_raw(tensor)
        return postprocess(outputs, self.spec, depth.shape[:2], self.score_threshold, self.nms_iou)

    def detect_rgb(self, rgb: NDArray[np.uint8]) -> list[Detection]:
        """Every bag box in an already colour-rendered image (H×W×3 RGB), best score first."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise DetectorInputError(f"rendered image must be H×W×3 uint8, got {rgb.shape} {rgb.dtype}")
        outputs = self.run_raw(
            rgb_to_input(rgb, self.spec.input_size_px, self.spec.training_aspect, self.spec.resize)
        )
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
