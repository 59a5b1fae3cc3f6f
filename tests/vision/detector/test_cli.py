"""`edge detect` and `edge bench detector` end to end on simulated captures."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.vision.capture import write_capture
from edge.vision.sim import random_scene, simulate_capture

runner = CliRunner()


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(7)
    capture = simulate_capture(random_scene(rng, cut=False), rng)
    return write_capture(tmp_path_factory.mktemp("cap") / "bag-0001", capture)


def test_detect_prints_boxes_per_frame(capture_dir: Path) -> None:
    result = runner.invoke(app, ["detect", str(capture_dir)])
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 3
    assert all(" bag " in line for line in lines)
    assert lines[0].startswith(f"{capture_dir} depth_-60.png -60.0°: bag 0.")


def test_detect_json_and_snapshot(capture_dir: Path, tmp_path: Path) -> None:
    snap = tmp_path / "snap.png"
    result = runner.invoke(app, ["detect", "--json", "--snapshot", str(snap), str(capture_dir)])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["model"].endswith("bag_yolofastestv2.onnx") and doc["graph"] in ("plain", "nchwc")
    frames = doc["captures"][0]["frames"]
    assert [f["angle_deg"] for f in frames] == [-60.0, 0.0, 60.0]
    assert all(any(d["label"] == "bag" for d in f["detections"]) for f in frames)
    image = cv2.imread(str(snap))
    assert image is not None and image.shape == (480, 3 * 640, 3)


def test_a_bad_capture_is_reported_and_the_others_still_run(capture_dir: Path, tmp_path: Path) -> None:
    missing = tmp_path / "missing"
    result = runner.invoke(app, ["detect", str(missing), str(capture_dir)])
    assert result.exit_code == 2
    assert f"error: {missing}: {missing}: capture directory not found" in result.stderr
    assert len(result.stdout.strip().splitlines()) == 3


def test_detect_with_a_missing_model_is_one_clear_error(capture_dir: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["detect", "--model", str(tmp_path / "x.onnx"), str(capture_dir)])
    assert result.exit_code == 2
    assert result.stderr.strip() == f"error: {tmp_path / 'x.onnx'}: detector model file not found"


def test_bench_detector_json_keys() -> None:
    result = runner.invoke(
        app, ["bench", "detector", "--json", "--images", "6", "--runs", "5", "--threads", "1"]
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert 0.0 <= doc["map50"] <= 1.0
    assert doc["heldout_images"] == 6
    assert doc["ort_ms_median"] > 0
    assert doc["graph"] in ("plain", "nchwc")
    assert set(doc["map50_by_graph"]) == set(doc["ort_ms_median_by_graph"]) == {"plain", "nchwc"}
    assert doc["ort_ms_median"] == doc["ort_ms_median_by_graph"][doc["graph"]]
    assert doc["machine"]["onnxruntime"] == doc["onnxruntime"] and doc["machine"]["cores"] >= 1
    try:
        import torch  # noqa: F401
    except ImportError:
        assert "torch_ms_median" not in doc
    else:
        assert doc["torch_ms_median"] > 0


def test_bench_detector_measures_a_held_out_set_with_artefacts() -> None:
    args = [
        "bench",
        "detector",
        "--json",
        "--images",
        "2",
        "--runs",
        "2",
        "--threads",
        "1",
        "--graph",
        "plain",
    ]
    result = runner.invoke(app, [*args, "--artefacts", "1"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["heldout_artefact_fraction"] == 1.0 and doc["heldout_wide_fraction"] == 0.0
    result = runner.invoke(app, [*args, "--wide", "2"])
    assert result.exit_code == 2
    assert "--artefacts and --wide are fractions in [0, 1], got 0.0 and 2.0" in result.output


def test_bench_and_detect_take_the_graph(capture_dir: Path) -> None:
    result = runner.invoke(
        app,
        ["bench", "detector", "--json", "--images", "2", "--runs", "2", "--threads", "1", "--graph", "plain"],
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["graph"] == "plain"
    result = runner.invoke(app, ["detect", "--graph", "gpu", str(capture_dir)])
    assert result.exit_code == 2
    assert result.stderr.strip() == "error: detector graph must be one of auto, plain, nchwc, got 'gpu'"


def test_train_dataset_renders_and_adds_seeds_to_one_root(tmp_path: Path) -> None:
    from edge.vision.detector.dataset import read_split

    root = tmp_path / "ds"
    for seed in (3, 4):
        r = runner.invoke(app, ["train", "dataset", "--out", str(root), "--images", "2", "--seed", str(seed)])
        assert r.exit_code == 0, r.output
        assert "2 views" in r.stdout and "written to" in r.stdout
    samples = read_split(root, "train")
    assert len(samples) == 4
    assert {smp.image_path.name.split("_")[0] for smp in samples} == {"s3", "s4"}
    assert sum(len(smp.boxes) for smp in samples) >= 4  # every scene has the station bag


def test_train_dataset_renders_artefact_and_16_9_variants(tmp_path: Path) -> None:
    from edge.vision.detector.dataset import WIDE_VIEWS, read_split

    root = tmp_path / "ds"
    args = ["train", "dataset", "--out", str(root), "--images", "4", "--seed", "3"]
    r = runner.invoke(app, [*args, "--artefacts", "1", "--wide", "1"])
    assert r.exit_code == 0, r.output
    samples = read_split(root, "train")
    assert all(smp.image_path.stem.endswith("_a_w") for smp in samples)
    assert {(smp.width_px, smp.height_px) for smp in samples} <= {(v.width, v.height) for v in WIDE_VIEWS}
    for smp in samples:
        assert np.all(smp.boxes[:, 3] <= smp.width_px + 1e-3) and np.all(
            smp.boxes[:, 4] <= smp.height_px + 1e-3
        )
    # Without variants the seed renders the scenes (and names) it always did; artefacts alone keep
    # the scenes and add the faults.
    names = {}
    for extra in ([], ["--artefacts", "1"]):
        out = tmp_path / f"run{len(extra)}"
        r = runner.invoke(
            app, ["train", "dataset", "--out", str(out), "--images", "2", "--seed", "3", *extra]
        )
        assert r.exit_code == 0, r.output
        names[len(extra)] = [smp.image_path.name for smp in read_split(out, "train")]
    assert names[0] == ["s3_00000_0_+000.0.png", "s3_00000_1_+041.4.png"]
    assert names[2] == ["s3_00000_0_+000.0_a.png", "s3_00000_1_+041.4_a.png"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--artefacts", "1.5"], "artefact fraction must be in [0, 1], got 1.5"),
        (["--seed", "424242"], "seed 424242 is the held-out seed of `edge bench detector`"),
        (["--seed", "-1"], "seed must be non-negative, got -1"),
        (["--images", "0"], "number of images must be at least 1, got 0"),
        (["--split", "test"], "split must be one of ('train', 'val'), got 'test'"),
    ],
)
def test_train_dataset_refuses_bad_settings(tmp_path: Path, args: list[str], message: str) -> None:
    r = runner.invoke(app, ["train", "dataset", "--out", str(tmp_path / "ds"), *args])
    assert r.exit_code == 2
    assert f"error: {message}" in r.output
    assert not (tmp_path / "ds" / "images").exists()


def test_train_dataset_will_not_mix_into_a_dataset_of_other_classes(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    root.mkdir()
    (root / "classes.txt").write_text("cat\ndog\n")
    r = runner.invoke(app, ["train", "dataset", "--out", str(root), "--images", "1"])
    assert r.exit_code == 2
    assert "classes ['cat', 'dog'] differ from the detector's ['bag', 'bag_partial']" in r.output
    assert (root / "classes.txt").read_text() == "cat\ndog\n"
