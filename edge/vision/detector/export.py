"""Export a trained detector to ONNX with the metadata inference decodes by.  Needs torch and onnx."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from numpy.typing import NDArray

from edge.vision.detector.infer import METADATA_KEY, ModelSpec
from edge.vision.detector.model import YoloFastestV2
from edge.vision.detector.spec import CLASSES, IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX, INPUT_SIZE_PX, STRIDES

OPSET = 17


def model_spec(anchors_px: NDArray[np.float32]) -> ModelSpec:
    """The inference-side description of a model trained with these anchors."""
    return ModelSpec(
        classes=CLASSES,
        input_size_px=INPUT_SIZE_PX,
        strides=STRIDES,
        anchors_px=np.asarray(anchors_px, np.float32),
        image_width_px=IMAGE_WIDTH_PX,
        image_height_px=IMAGE_HEIGHT_PX,
    )


def export_onnx(model: YoloFastestV2, anchors_px: NDArray[np.float32], path: str | Path) -> Path:
    """Write ``model`` (activations inside the graph, NHWC outputs) to ``path`` and return it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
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
                str(path),
                opset_version=OPSET,
                input_names=["images"],
                output_names=[f"stride{s}" for s in STRIDES],
                dynamo=False,
            )
    finally:
        model.train(was_training)
        model.export = was_export
    proto = onnx.load(str(path))
    entry = proto.metadata_props.add()
    entry.key = METADATA_KEY
    entry.value = model_spec(anchors_px).to_json()
    proto.producer_name = "edge-bagdim"
    proto.doc_string = "Yolo-FastestV2 bag detector on colour-rendered depth (classes: bag, bag_partial)"
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    return path
