"""The shipped ONNX graph back to torch weights (skipped without the train extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="converting to torch needs torch (pip install '.[train]')")
pytest.importorskip("onnx", reason="reading the graph needs onnx (pip install '.[train]')")

from edge.vision.detector.convert import (  # noqa: E402
    CONVERT_TOLERANCE,
    ConvertError,
    calibrate_batchnorm,
    check_against_onnx,
    onnx_to_model,
)
from edge.vision.detector.export import export_checkpoint, torch_outputs  # noqa: E402
from edge.vision.detector.infer import DetectorROI, default_model_path  # noqa: E402
from edge.vision.detector.spec import depth_to_input  # noqa: E402
from edge.vision.detector.train import TrainConfig, train_detector  # noqa: E402
from edge.vision.sim import random_scene, render_views  # noqa: E402

from .toy import write_toy_dataset  # noqa: E402


@pytest.fixture(scope="module")
def station_inputs() -> np.ndarray:
    """Real inputs (station renders) and a random one: (N, 3, 352, 352)."""
    rng = np.random.default_rng(5)
    views = render_views(random_scene(rng, cut=False), rng, angles_deg=[0.0, 60.0])
    noise = np.random.default_rng(0).random((1, 3, 352, 352), dtype=np.float32)
    return np.concatenate([*(depth_to_input(v.depth_m) for v in views), noise])


def test_the_shipped_graph_converts_to_a_torch_model_that_agrees_with_onnx_runtime(
    station_inputs: np.ndarray,
) -> None:
    model, anchors = onnx_to_model(default_model_path())
    np.testing.assert_allclose(anchors, DetectorROI(None).spec.anchors_px)
    assert check_against_onnx(model, default_model_path(), station_inputs) <= CONVERT_TOLERANCE


def test_calibrated_batchnorms_keep_the_eval_function_and_carry_the_data_statistics(
    station_inputs: np.ndarray,
) -> None:
    model, _ = onnx_to_model(default_model_path())
    before = torch_outputs(model, station_inputs[:1])
    images = (station_inputs[:2].transpose(0, 2, 3, 1) * 255.0).round().astype(np.uint8)
    calibrate_batchnorm(model, images)
    after = torch_outputs(model, station_inputs[:1])
    for a, b in zip(before, after, strict=True):
        assert float(np.max(np.abs(a - b))) < CONVERT_TOLERANCE
    first_bn = model.backbone.first_conv[1]
    assert float(first_bn.running_var.mean()) != pytest.approx(1.0, abs=1e-3)  # not the identity any more
    # In training mode a batch like the calibration images now normalises to about what eval does.
    model.train()
    with torch.no_grad():
        train_out = model(torch.from_numpy(station_inputs[:2]))
    model.eval()
    with torch.no_grad():
        eval_out = model(torch.from_numpy(station_inputs[:2]))
    for a, b in zip(train_out, eval_out, strict=True):
        assert float((a - b).abs().max()) < 0.05 * float(b.abs().max())


def test_a_converted_checkpoint_exports_to_the_same_detections(
    tmp_path: Path, station_inputs: np.ndarray
) -> None:
    from edge.vision.detector.convert import write_checkpoint

    model, anchors = onnx_to_model(default_model_path())
    ckpt = write_checkpoint(model, anchors, tmp_path / "shipped.pt", str(default_model_path()))
    again = export_checkpoint(ckpt, tmp_path)
    assert check_against_onnx(model, again, station_inputs) <= CONVERT_TOLERANCE


def test_files_that_are_not_a_detector_export_are_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not an onnx file")
    with pytest.raises(ConvertError, match=rf"{bad}: not a readable ONNX file"):
        onnx_to_model(bad)
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", ["images"], ["out"])],
        "tiny",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 352, 352])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 3, 352, 352])],
    )
    plain = tmp_path / "plain.onnx"
    onnx.save(helper.make_model(graph), str(plain))
    with pytest.raises(ConvertError, match=rf"{plain}: no 'edge_detector' metadata"):
        onnx_to_model(plain)


def test_training_can_start_from_the_shipped_onnx_model(tmp_path: Path) -> None:
    root = write_toy_dataset(tmp_path / "ds", n_train=8, n_val=4, seed=3)
    cfg = TrainConfig(
        out_dir=str(tmp_path / "run"),
        dataset=str(root),
        epochs=1,
        batch_size=4,
        threads=1,
        init_onnx=str(default_model_path()),
    )
    result = train_detector(cfg)
    assert result.anchors_px == np.round(DetectorROI(None).spec.anchors_px.astype(np.float64), 1).tolist()
    assert f"--init-onnx {default_model_path()}" in result.model_card.read_text()
    with pytest.raises(Exception, match="start from a checkpoint or from an ONNX file, not both"):
        train_detector(TrainConfig(out_dir=str(tmp_path / "x"), init_checkpoint="a.pt", init_onnx="b.onnx"))
