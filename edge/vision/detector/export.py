"""Export a trained detector to ONNX with the metadata inference decodes by.  Needs torch and onnx.

Two graphs of the same weights are written: the plain one (``torch.onnx.export``), which every
ONNX Runtime build runs well, and beside it the NCHWc graph (`edge.vision.detector.nchwc`), which
is faster where ONNX Runtime has blocked-channel kernels (x86-64).  Both are checked against the
torch model before the export returns.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from numpy.typing import NDArray

from edge.errors import EdgeError
from edge.vision.detector.decode import METADATA_KEY, ModelSpec
from edge.vision.detector.infer import DEFAULT_MODEL_NAME, SOURCE_KEY, nchwc_path
from edge.vision.detector.model import YoloFastestV2
from edge.vision.detector.nchwc import build_nchwc_graph
from edge.vision.detector.spec import (
    CLASSES,
    IMAGE_HEIGHT_PX,
    IMAGE_WIDTH_PX,
    INPUT_RESIZE,
    INPUT_SIZE_PX,
    STRIDES,
)

OPSET = 17
EXPORT_TOLERANCE = 1e-4  # largest difference from torch allowed in any activated output (0..1)


class ExportError(EdgeError, RuntimeError):
    """An exported graph does not compute what the torch model computes."""


def model_spec(anchors_px: NDArray[np.float32]) -> ModelSpec:
    """The inference-side description of a model trained with these anchors."""
    return ModelSpec(
        classes=CLASSES,
        input_size_px=INPUT_SIZE_PX,
        strides=STRIDES,
        anchors_px=np.asarray(anchors_px, np.float32),
        image_width_px=IMAGE_WIDTH_PX,
        image_height_px=IMAGE_HEIGHT_PX,
        resize=INPUT_RESIZE,
    )


def export_onnx(model: YoloFastestV2, anchors_px: NDArray[np.float32], path: str | Path) -> Path:
    """Write ``model`` (activations inside the graph, NHWC outputs) to ``path`` and return it.

    The NCHWc graph goes to `nchwc_path` (``path``), carrying the SHA-256 of the plain file so
    inference can tell a stale pair.  Both are run against the torch model on one input before they
    replace any files there; a difference over `EXPORT_TOLERANCE` raises `ExportError` and writes
    nothing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    staged_plain = path.with_name(f".{path.name}.partial")
    staged_nchwc = path.with_name(f".{nchwc_path(path).name}.partial")
    was_training, was_export = model.training, model.export
    model.eval()
    model.export = True
    dummy = torch.zeros(1, 3, INPUT_SIZE_PX, INPUT_SIZE_PX)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(
                model,
                (dummy,),
                str(staged_plain),
                opset_version=OPSET,
                input_names=["images"],
                output_names=[f"stride{s}" for s in STRIDES],
                dynamo=False,
            )
        proto = onnx.load(str(staged_plain))
        entry = proto.metadata_props.add()
        entry.key = METADATA_KEY
        entry.value = model_spec(anchors_px).to_json()
        proto.producer_name = "edge-bagdim"
        proto.doc_string = "Yolo-FastestV2 bag detector on colour-rendered depth (classes: bag, bag_partial)"
        onnx.checker.check_model(proto)
        onnx.save(proto, str(staged_plain))
        blocked = build_nchwc_graph(model, proto)
        blocked.metadata_props.add(
            key=SOURCE_KEY, value=hashlib.sha256(staged_plain.read_bytes()).hexdigest()
        )
        onnx.save(blocked, str(staged_nchwc))
        _check_against_torch(model, {path: staged_plain, nchwc_path(path): staged_nchwc})
        # Only a checked pair replaces what is there; a crash between the two leaves a pair whose
        # hashes do not match, which the loader refuses.
        staged_plain.replace(path)
        staged_nchwc.replace(nchwc_path(path))
    finally:
        model.train(was_training)
        model.export = was_export
        staged_plain.unlink(missing_ok=True)
        staged_nchwc.unlink(missing_ok=True)
    return path


def export_checkpoint(checkpoint: str | Path, out_dir: str | Path | None = None) -> Path:
    """Export a checkpoint of `edge train detector` again (both graphs); the plain file's path.

    For a new graph builder or ONNX version: the training run is not repeated.  Writes to
    ``out_dir`` (default: beside the checkpoint), replacing the graphs there.
    """
    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise ExportError(f"{checkpoint}: checkpoint not found")
    try:
        state = torch.load(checkpoint, weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises pickle, zip and runtime errors alike for bad files
        raise ExportError(f"{checkpoint}: not a torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or "model" not in state or "anchors_px" not in state:
        raise ExportError(
            f"{checkpoint}: not an `edge train detector` checkpoint (needs 'model' and 'anchors_px')"
        )
    model = YoloFastestV2()
    try:
        model.load_state_dict(state["model"])
        anchors = np.asarray(state["anchors_px"], np.float32).reshape(len(STRIDES), -1, 2)
    except (RuntimeError, ValueError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise ExportError(f"{checkpoint}: weights do not fit this architecture ({first})") from None
    out = Path(out_dir) if out_dir is not None else checkpoint.parent
    return export_onnx(model, anchors, out / DEFAULT_MODEL_NAME)


def torch_outputs(model: YoloFastestV2, x: NDArray[np.float32]) -> list[NDArray[np.float32]]:
    """What an exported graph must give for input ``x``: ``model``'s activated NHWC maps in eval mode."""
    was_training, was_export = model.training, model.export
    model.eval()
    model.export = True
    try:
        with torch.inference_mode():
            return [o.numpy() for o in model(torch.from_numpy(x))]
    finally:
        model.train(was_training)
        model.export = was_export


def _check_against_torch(model: YoloFastestV2, files: dict[Path, Path], seed: int = 0) -> None:
    """Raise `ExportError` unless each file gives `torch_outputs` of ``model`` for one input.

    ``files`` maps the name to report (the file's destination) to the file to run.
    """
    import onnxruntime as ort

    x = np.random.default_rng(seed).random((1, 3, INPUT_SIZE_PX, INPUT_SIZE_PX), dtype=np.float32)
    expected = torch_outputs(model, x)
    for name, p in files.items():
        session = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
        got = session.run(None, {session.get_inputs()[0].name: x})
        for want, have in zip(expected, got, strict=True):
            worst = float(np.max(np.abs(want - np.asarray(have))))
            if worst > EXPORT_TOLERANCE:
                raise ExportError(
                    f"{name}: output differs from the torch model by {worst:.2e} (> {EXPORT_TOLERANCE:.0e}); "
                    "the graph builder does not match the architecture"
                )
