"""The NCHWc graph: same outputs as the torch model, none of the layout breaks, and its export."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="NCHWc graph tests need torch (pip install '.[train]')")
onnx = pytest.importorskip("onnx", reason="NCHWc graph tests need onnx (pip install '.[train]')")

import onnxruntime as ort  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

import edge.vision.detector.export as export_mod  # noqa: E402
from edge.cli import app  # noqa: E402
from edge.vision.detector.export import (  # noqa: E402
    ExportError,
    export_checkpoint,
    export_onnx,
    torch_outputs,
)
from edge.vision.detector.infer import (  # noqa: E402
    SOURCE_KEY,
    DetectorROI,
    blocked_kernels_expected,
    nchwc_path,
)
from edge.vision.detector.model import YoloFastestV2  # noqa: E402
from edge.vision.detector.nchwc import build_nchwc_graph, padded  # noqa: E402

ANCHORS = np.array([[[30, 40], [50, 60], [70, 50]], [[100, 80], [140, 120], [200, 160]]], np.float32)
runner = CliRunner()


def _trained_looking_model(seed: int) -> YoloFastestV2:
    """Random weights and BatchNorm statistics far from identity, so folding them is tested."""
    torch.manual_seed(seed)
    model = YoloFastestV2()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.2, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
    return model.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[YoloFastestV2, Path]:
    model = _trained_looking_model(1)
    return model, export_onnx(model, ANCHORS, tmp_path_factory.mktemp("export") / "m.onnx")


def _run(path: Path, x: np.ndarray, **kwargs: object) -> list[np.ndarray]:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"], **kwargs)
    return [np.asarray(o) for o in session.run(None, {"images": x})]


def test_nchwc_graph_computes_what_the_torch_model_computes(exported: tuple[YoloFastestV2, Path]) -> None:
    model, path = exported
    x = np.random.default_rng(7).random((1, 3, 352, 352), dtype=np.float32)
    want = torch_outputs(model, x)
    # With and without ONNX Runtime's layout rewrite: the graph is right on any CPU.
    for kwargs in ({}, {"disabled_optimizers": ["NchwcTransformer"]}):
        got = _run(nchwc_path(path), x, **kwargs)
        assert [g.shape for g in got] == [(1, 22, 22, 17), (1, 11, 11, 17)]
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-5)


def test_nchwc_graph_has_no_shuffle_split_or_unaligned_tensor(exported: tuple[YoloFastestV2, Path]) -> None:
    proto = onnx.load(str(nchwc_path(exported[1])))
    ops = [n.op_type for n in proto.graph.node]
    assert not {"Reshape", "Split", "Slice"} & set(ops)
    assert ops.count("Transpose") == 2  # the two NHWC outputs, nothing inside
    constants = {i.name for i in proto.graph.initializer}
    for node in proto.graph.node:
        if node.op_type == "Gather":  # only ever over stored weights, folded at session start
            assert node.input[0] in constants or node.input[0].startswith("gather_")
    shapes = onnx.shape_inference.infer_shapes(proto).graph.value_info
    backbone_widths = {
        v.type.tensor_type.shape.dim[1].dim_value
        for v in shapes
        if len(v.type.tensor_type.shape.dim) == 4 and v.type.tensor_type.shape.dim[2].dim_value >= 11
    }
    head = {72, 12, 3, 2, 17}  # the FPN's width and the output convolutions
    assert all(w % 16 == 0 for w in backbone_widths - head), sorted(backbone_widths)


@pytest.mark.skipif(not blocked_kernels_expected(), reason="ONNX Runtime has NCHWc kernels on x86-64 only")
def test_onnx_runtime_keeps_the_nchwc_graph_blocked(
    exported: tuple[YoloFastestV2, Path], tmp_path: Path
) -> None:
    def reorders(path: Path) -> int:
        opts = ort.SessionOptions()
        opts.optimized_model_filepath = str(tmp_path / f"opt-{path.name}")
        opts.log_severity_level = 3  # it warns that the saved graph is specific to this CPU
        ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        nodes = onnx.load(opts.optimized_model_filepath).graph.node
        return sum(n.op_type in ("ReorderInput", "ReorderOutput") for n in nodes)

    plain, blocked = reorders(exported[1]), reorders(nchwc_path(exported[1]))
    # The plain graph leaves and re-enters the blocked layout around every unit; the NCHWc graph
    # only where the six output convolutions hand their maps to the activations.
    assert plain >= 30 and blocked <= 8, (plain, blocked)


def test_export_writes_both_graphs_and_pairs_them(exported: tuple[YoloFastestV2, Path]) -> None:
    _, path = exported
    blocked = nchwc_path(path)
    assert blocked.name == "m.nchwc.onnx" and blocked.stat().st_size < 2 * 1024 * 1024
    meta = {e.key: e.value for e in onnx.load(str(blocked)).metadata_props}
    assert meta[SOURCE_KEY] == hashlib.sha256(path.read_bytes()).hexdigest()
    roi = DetectorROI(path, graph="nchwc")
    assert roi.graph == "nchwc" and roi.graph_path == blocked
    np.testing.assert_allclose(roi.spec.anchors_px, ANCHORS)


def test_padding_rounds_up_to_whole_blocks() -> None:
    assert [padded(n) for n in (1, 16, 24, 32, 33, 72)] == [16, 16, 32, 32, 48, 80]


def test_export_refuses_a_graph_that_does_not_match_the_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    other = _trained_looking_model(2)
    monkeypatch.setattr(export_mod, "build_nchwc_graph", lambda _model, tpl: build_nchwc_graph(other, tpl))
    with pytest.raises(
        ExportError, match=rf"{tmp_path / 'm.nchwc.onnx'}: output differs from the torch model by"
    ):
        export_onnx(_trained_looking_model(1), ANCHORS, tmp_path / "m.onnx")
    assert list(tmp_path.iterdir()) == []  # nothing half-checked is left to load


def test_export_checkpoint_reexports_both_graphs(
    tmp_path: Path, exported: tuple[YoloFastestV2, Path]
) -> None:
    model, path = exported
    ckpt = tmp_path / "checkpoint.pt"
    torch.save({"model": model.state_dict(), "anchors_px": ANCHORS.tolist()}, ckpt)
    out = export_checkpoint(ckpt, tmp_path / "again")
    assert out.read_bytes() == path.read_bytes()
    assert nchwc_path(out).read_bytes() == nchwc_path(path).read_bytes()
    result = runner.invoke(app, ["train", "export", str(ckpt)])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "bag_yolofastestv2.nchwc.onnx").is_file()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, r"checkpoint.pt: checkpoint not found"),
        (b"not a checkpoint", r"checkpoint.pt: not a torch checkpoint \("),
        ({"weights": {}}, r"checkpoint.pt: not an `edge train detector` checkpoint"),
        ({"model": {"x": 1}, "anchors_px": ANCHORS.tolist()}, r"checkpoint.pt: weights do not fit this arch"),
    ],
)
def test_export_checkpoint_refuses_bad_files(tmp_path: Path, content: object, message: str) -> None:
    ckpt = tmp_path / "checkpoint.pt"
    if isinstance(content, bytes):
        ckpt.write_bytes(content)
    elif content is not None:
        torch.save(content, ckpt)
    with pytest.raises(ExportError, match=message):
        export_checkpoint(ckpt)
    result = runner.invoke(app, ["train", "export", str(ckpt)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert result.stderr.startswith(f"error: {ckpt}: ")
    assert not (tmp_path / "bag_yolofastestv2.onnx").exists()
