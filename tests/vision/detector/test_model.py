"""The torch architecture, the training loss and the ONNX export (skipped without the train extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip(
    "torch", reason="architecture and export tests need torch (pip install '.[train]')"
)
pytest.importorskip("onnx", reason="export tests need onnx (pip install '.[train]')")

from edge.vision.detector.export import export_onnx, torch_outputs  # noqa: E402
from edge.vision.detector.infer import DetectorROI  # noqa: E402
from edge.vision.detector.model import YoloFastestV2, count_parameters  # noqa: E402
from edge.vision.detector.train import (  # noqa: E402
    TrainConfig,
    build_targets,
    make_batch,
    train_detector,
    yolo_loss,
)

from .toy import write_toy_dataset  # noqa: E402

ANCHORS = np.array([[[30, 40], [50, 60], [70, 50]], [[100, 80], [140, 120], [200, 160]]], np.float32)


@pytest.fixture(scope="module")
def model() -> YoloFastestV2:
    torch.manual_seed(0)
    return YoloFastestV2().eval()


def test_output_shapes_and_parameter_count(model: YoloFastestV2) -> None:
    with torch.no_grad():
        outs = model(torch.zeros(2, 3, 352, 352))
    # Per cell: 3 anchors × 4 box values, 3 objectness values, 2 shared class scores.
    assert [tuple(o.shape) for o in outs] == [(2, 22, 22, 17), (2, 11, 11, 17)]
    assert count_parameters(model) == 208_313  # the 80-class reference has ~0.24 M; 2 classes shrink the head


def test_stage_layout_matches_the_reference(model: YoloFastestV2) -> None:
    stages = [model.backbone.stage2, model.backbone.stage3, model.backbone.stage4]
    assert [len(s) for s in stages] == [4, 8, 4]
    with torch.no_grad():
        c2, c3 = model.backbone(torch.zeros(1, 3, 352, 352))
    assert tuple(c2.shape) == (1, 96, 22, 22) and tuple(c3.shape) == (1, 192, 11, 11)
    assert model.fpn.conv1x1_16[0].out_channels == 72
    assert model.fpn.cls_head_16[0].kernel_size == (5, 5) and model.fpn.cls_head_16[0].groups == 72


def test_onnx_export_matches_torch_and_has_activations_in_graph(model: YoloFastestV2, tmp_path: Path) -> None:
    path = export_onnx(model, ANCHORS, tmp_path / "m.onnx")
    assert path.stat().st_size < 2 * 1024 * 1024
    roi = DetectorROI(path, threads=1, graph="plain")  # the NCHWc graph: test_nchwc.py
    np.testing.assert_allclose(roi.spec.anchors_px, ANCHORS)
    x = np.random.default_rng(0).random((1, 3, 352, 352), dtype=np.float32)
    ort_out = sorted(roi.run_raw(x), key=lambda o: -o.shape[1])
    torch_out = torch_outputs(model, x)
    for a, b in zip(ort_out, torch_out, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)
        assert a.min() >= 0.0 and a.max() <= 1.0
        np.testing.assert_allclose(a[..., 15:].sum(-1), 1.0, atol=1e-5)  # softmax over the classes


def test_build_targets_uses_the_cell_and_its_two_nearest_neighbours() -> None:
    # One box centred at grid (5.3, 7.8), size equal to anchor 0; anchors 1 and 2 are > 4× off.
    anchors = torch.tensor([[2.0, 3.0], [20.0, 30.0], [0.2, 0.3]])
    targets = torch.tensor([[0.0, 1.0, 5.3, 7.8, 2.0, 3.0]])
    b, a, gi, gj, tbox, anc, cls = build_targets(targets, anchors, grid=22)
    cells = sorted(zip(gi.tolist(), gj.tolist(), strict=True))
    assert cells == [(4, 7), (5, 7), (5, 8)]
    assert a.tolist() == [0, 0, 0] and cls.tolist() == [1, 1, 1] and b.tolist() == [0, 0, 0]
    by_cell = {(int(i), int(j)): t for i, j, t in zip(gi, gj, tbox, strict=True)}
    np.testing.assert_allclose(by_cell[(5, 7)].numpy(), [0.3, 0.8, 2.0, 3.0], atol=1e-5)
    np.testing.assert_allclose(by_cell[(4, 7)].numpy(), [1.3, 0.8, 2.0, 3.0], atol=1e-5)
    np.testing.assert_allclose(by_cell[(5, 8)].numpy(), [0.3, -0.2, 2.0, 3.0], atol=1e-5)
    assert torch.equal(anc, anchors[[0, 0, 0]])


def test_loss_falls_when_fitting_one_batch() -> None:
    torch.manual_seed(0)
    net = YoloFastestV2()
    x = torch.rand(2, 3, 352, 352)
    targets = torch.tensor([[0, 0, 120.0, 150.0, 90.0, 70.0], [1, 1, 40.0, 200.0, 80.0, 140.0]])
    anchors = torch.from_numpy(ANCHORS)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    with torch.no_grad():
        first, _ = yolo_loss(net(x), targets, anchors)
    for _ in range(15):
        loss, _ = yolo_loss(net(x), targets, anchors)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        last, parts = yolo_loss(net(x), targets, anchors)
    assert last.item() < 0.6 * first.item()
    assert set(parts) == {"box", "obj", "cls"}


def test_training_is_deterministic_and_writes_model_and_card(tmp_path: Path) -> None:
    root = write_toy_dataset(tmp_path / "ds", n_train=8, n_val=4, seed=3)
    runs = []
    for k in range(2):
        cfg = TrainConfig(
            out_dir=str(tmp_path / f"run{k}"), dataset=str(root), epochs=1, batch_size=4, threads=1
        )
        runs.append(train_detector(cfg))
    a = torch.load(runs[0].checkpoint, weights_only=True)["model"]
    b = torch.load(runs[1].checkpoint, weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert runs[0].onnx_path.read_bytes() == runs[1].onnx_path.read_bytes()
    card = runs[0].model_card.read_text()
    assert "Validation mAP@0.5" in card and "--epochs 1 --seed 0" in card
    assert "no flips (the sensor is not mirror-symmetric)" in card and "--hflip" not in card
    DetectorROI(runs[0].onnx_path)  # the exported file passes the loader's checks


def test_patience_stops_when_validation_stops_improving(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import edge.vision.detector.train as train_mod

    scores = iter([0.5, 0.7, 0.6, 0.65, 0.9, 0.95])  # best at epoch 2, then two epochs without a better one
    monkeypatch.setattr(
        train_mod, "mean_ap", lambda *a, **k: (next(scores), {"bag": 0.0, "bag_partial": 0.0})
    )
    root = write_toy_dataset(tmp_path / "ds", n_train=8, n_val=2, seed=5)
    cfg = TrainConfig(
        out_dir=str(tmp_path / "run"), dataset=str(root), epochs=6, batch_size=4, threads=1, patience=2
    )
    result = train_detector(cfg)
    assert (result.epochs_run, result.best_epoch, result.stopped_early) == (4, 2, True)
    assert torch.load(result.checkpoint, weights_only=True)["epoch"] == 2
    card = result.model_card.read_text()
    assert "Best epoch on validation: 2 (stopped after 2 epochs without a better one)" in card
    assert "--patience 2" in card


def test_bad_training_settings_are_refused(tmp_path: Path) -> None:
    from edge.vision.detector.train import TrainingError

    with pytest.raises(TrainingError, match="epochs must be at least 1, got 0"):
        train_detector(TrainConfig(out_dir=str(tmp_path), epochs=0))
    with pytest.raises(TrainingError, match=r"horizontal flip probability must be in \[0, 1\], got 1.5"):
        train_detector(TrainConfig(out_dir=str(tmp_path), hflip=1.5))
    with pytest.raises(TrainingError, match="patience must be at least 1 epoch, got 0"):
        train_detector(TrainConfig(out_dir=str(tmp_path), patience=0))


def test_a_flipped_image_carries_its_mirrored_box() -> None:
    images = np.zeros((1, 352, 352, 3), np.uint8)
    images[0, 100:150, 10:60] = 255  # a box hard against the left edge, where the no-data band is
    targets = [np.array([[1, 10, 100, 60, 150]], np.float32)]
    idx = np.array([0, 0])
    x, tgt = make_batch(images, targets, idx, np.array([False, True]))
    assert x[0, :, 120, 30].min() == 1.0 and x[1, :, 120, 30].max() == 0.0
    assert x[1, :, 120, 352 - 30].min() == 1.0
    np.testing.assert_allclose(tgt[0].numpy(), [0, 1, 35, 125, 50, 50])
    np.testing.assert_allclose(tgt[1].numpy(), [1, 1, 352 - 35, 125, 50, 50])
