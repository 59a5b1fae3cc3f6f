"""The shipped detector through ONNX Runtime: loading, finding bags in simulated views, bad input."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from edge.vision.config import DetectorSection
from edge.vision.detector.decode import DetectorModelError, box_iou
from edge.vision.detector.infer import (
    DetectorInputError,
    DetectorROI,
    default_model_path,
    detector_from_config,
    load_default_detector,
    nchwc_path,
    resolve_graph,
)
from edge.vision.detector.spec import CLASSES
from edge.vision.sim import random_scene, render_views


@pytest.fixture(scope="module")
def detector() -> DetectorROI:
    return load_default_detector(threads=1)


def test_shipped_model_is_package_data_with_its_card() -> None:
    models = resources.files("edge.vision.detector").joinpath("models")
    assert models.joinpath("bag_yolofastestv2.onnx").is_file()
    assert models.joinpath("bag_yolofastestv2.nchwc.onnx").is_file()
    assert models.joinpath("MODEL_CARD.md").is_file()
    assert default_model_path().stat().st_size < 2 * 1024 * 1024
    assert nchwc_path(default_model_path()).stat().st_size < 2 * 1024 * 1024


def test_the_shipped_graphs_find_the_same_boxes() -> None:
    plain = DetectorROI(None, graph="plain", score_threshold=0.05)
    blocked = DetectorROI(None, graph="nchwc", score_threshold=0.05)
    assert (plain.graph, blocked.graph) == ("plain", "nchwc")
    rng = np.random.default_rng(21)
    compared = 0
    for cut in (False, True):
        for view in render_views(random_scene(rng, cut=cut), rng):
            a, b = plain.detect(view.depth_m), blocked.detect(view.depth_m)
            assert [d.label for d in a] == [d.label for d in b]
            for da, db in zip(a, b, strict=True):
                assert abs(da.score - db.score) < 1e-4
                assert (
                    max(abs(da.x0 - db.x0), abs(da.y0 - db.y0), abs(da.x1 - db.x1), abs(da.y1 - db.y1)) < 0.01
                )
                compared += 1
    assert compared >= 6


@pytest.mark.parametrize(
    ("machine", "vector", "graph", "expected"),
    [
        ("x86_64", "avx512", "auto", "nchwc"),
        ("AMD64", "avx512", "auto", "nchwc"),
        ("x86_64", "avx2", "auto", "plain"),  # measured the slower there (docs/detector.md)
        ("x86_64", "unknown", "auto", "plain"),
        ("aarch64", "neon", "auto", "plain"),
        ("armv7l", "neon", "auto", "plain"),
        ("aarch64", "neon", "nchwc", "nchwc"),
        ("x86_64", "avx2", "nchwc", "nchwc"),
        ("x86_64", "avx512", "plain", "plain"),
    ],
)
def test_graph_choice_by_platform(
    monkeypatch: pytest.MonkeyPatch, machine: str, vector: str, graph: str, expected: str
) -> None:
    import edge.vision.detector.infer as infer

    monkeypatch.setattr(infer.platform, "machine", lambda: machine)
    monkeypatch.setattr(infer, "_vector_extension", lambda: vector)
    path, chosen = resolve_graph(default_model_path(), graph)
    assert chosen == expected
    assert path == (nchwc_path(default_model_path()) if expected == "nchwc" else default_model_path())


def test_auto_runs_the_plain_graph_of_a_model_without_an_nchwc_file(tmp_path: Path) -> None:
    path = tmp_path / "mine.onnx"
    path.write_bytes(default_model_path().read_bytes())
    assert DetectorROI(path, graph="auto").graph == "plain"
    with pytest.raises(
        DetectorModelError,
        match=rf"{tmp_path / 'mine.nchwc.onnx'}: NCHWc graph not found \(graph = \"nchwc\"",
    ):
        DetectorROI(path, graph="nchwc")


def test_an_nchwc_graph_of_another_model_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "mine.onnx"
    path.write_bytes(b"a different model's plain file")
    nchwc_path(path).write_bytes(nchwc_path(default_model_path()).read_bytes())
    with pytest.raises(
        DetectorModelError, match=rf"{nchwc_path(path)}: NCHWc graph was not built from {path}"
    ):
        DetectorROI(path, graph="nchwc")


def test_a_corrupt_nchwc_graph_is_named(tmp_path: Path) -> None:
    path = tmp_path / "mine.onnx"
    path.write_bytes(default_model_path().read_bytes())
    nchwc_path(path).write_bytes(nchwc_path(default_model_path()).read_bytes()[:4000])
    with pytest.raises(DetectorModelError, match=rf"{nchwc_path(path)}: not a loadable ONNX model"):
        DetectorROI(path, graph="nchwc")


def test_an_unknown_graph_is_refused() -> None:
    with pytest.raises(
        DetectorModelError, match=r"detector graph must be one of auto, plain, nchwc, got 'gpu'"
    ):
        DetectorROI(None, graph="gpu")


def test_shipped_model_describes_itself(detector: DetectorROI) -> None:
    assert detector.spec.classes == CLASSES
    assert detector.spec.input_size_px == 352
    assert detector.spec.strides == (16, 32)
    assert detector.spec.anchors_px.shape == (2, 3, 2)


def test_one_session_per_model_and_thread_count(detector: DetectorROI) -> None:
    again = DetectorROI(None, threads=1, score_threshold=0.5)
    assert again._session is detector._session


def test_the_session_keeps_no_memory_arena(detector: DetectorROI) -> None:
    # ONNX Runtime's arena keeps its peak allocation for the life of the worker (issue 16).
    assert detector._session.get_session_options().enable_cpu_mem_arena is False


def station_bag_box(boxes: list) -> np.ndarray:  # type: ignore[type-arg]
    """The label box nearest the image centre: the bag on the station, not a neighbour."""
    centres = [((b.x0 + b.x1) / 2 - 320) ** 2 + ((b.y0 + b.y1) / 2 - 240) ** 2 for b in boxes]
    b = boxes[int(np.argmin(centres))]
    return np.array([b.x0, b.y0, b.x1, b.y1]), b.label


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_finds_the_whole_bag_in_each_station_view(detector: DetectorROI, seed: int) -> None:
    rng = np.random.default_rng(seed)
    spec = random_scene(rng, cut=False)
    for view in render_views(spec, rng):
        truth, label = station_bag_box(view.boxes)
        assert label == "bag"
        dets = detector.detect(view.depth_m)
        boxes = np.array([[d.x0, d.y0, d.x1, d.y1] for d in dets if d.label == "bag"]).reshape(-1, 4)
        assert len(boxes), f"no bag found at {view.angle_deg}° (seed {seed})"
        assert box_iou(truth, boxes).max() >= 0.7, f"bag box off at {view.angle_deg}° (seed {seed})"


@pytest.mark.parametrize("seed", [21, 22])
def test_a_bag_cut_by_the_top_view_is_bag_partial(detector: DetectorROI, seed: int) -> None:
    rng = np.random.default_rng(seed)
    spec = random_scene(rng, cut=True)
    view = render_views(spec, rng, angles_deg=[0.0])[0]
    partial = [np.array([b.x0, b.y0, b.x1, b.y1]) for b in view.boxes if b.label == "bag_partial"]
    assert partial
    dets = detector.detect(view.depth_m)
    found = np.array([[d.x0, d.y0, d.x1, d.y1] for d in dets if d.label == "bag_partial"]).reshape(-1, 4)
    assert len(found)
    assert max(box_iou(p, found).max() for p in partial) >= 0.5


@pytest.mark.parametrize("seed", [31, 33, 34])
def test_a_half_resolution_view_finds_the_bag_as_well(detector: DetectorROI, seed: int) -> None:
    # 320×240 has the training view's field of view, so the network sees nearly the same picture.
    rng = np.random.default_rng(seed)
    view = render_views(random_scene(rng, cut=False), rng, angles_deg=[0.0])[0]
    truth, label = station_bag_box(view.boxes)
    assert label == "bag"

    def best_iou(depth: np.ndarray, scale: float) -> float:
        found = [[d.x0, d.y0, d.x1, d.y1] for d in detector.detect(depth) if d.label == "bag"]
        if not found:
            return 0.0
        return float(box_iou(truth, np.array(found, np.float64).reshape(-1, 4) * scale).max())

    assert best_iou(view.depth_m, 1.0) >= 0.85
    assert best_iou(np.ascontiguousarray(view.depth_m[::2, ::2]), 2.0) >= 0.85


@pytest.mark.parametrize("seed", [31, 33])
def test_a_16_9_view_gives_its_boxes_in_its_own_pixels(detector: DetectorROI, seed: int) -> None:
    # The middle 640×360 of a station view: letterboxed back to 4:3, the network sees the bag as it
    # was, and the boxes come back in the crop's own pixels (60 rows above it cut off).
    rng = np.random.default_rng(seed)
    view = render_views(random_scene(rng, cut=False), rng, angles_deg=[0.0])[0]
    truth, _ = station_bag_box(view.boxes)
    assert truth[1] >= 60 and truth[3] <= 420
    crop = np.ascontiguousarray(view.depth_m[60:420])
    found = [[d.x0, d.y0, d.x1, d.y1] for d in detector.detect(crop) if d.label == "bag"]
    assert found, f"no bag in the 16:9 crop (seed {seed})"
    assert box_iou(truth - [0, 60, 0, 60], np.array(found, np.float64)).max() >= 0.85
    for d in detector.detect(crop):
        assert 0 <= d.x0 < d.x1 <= 640 and 0 <= d.y0 < d.y1 <= 360


def _plain_input(depth: NDArray[np.float32], resize: str) -> NDArray[np.float32]:
    """The model's input built without any letterbox step, as before letterboxing: the render
    area-resized, or (``"depth_mean"``) depth and validity block-averaged in numpy, resized
    bilinearly, and the render's colour of the mean valid depth scaled by the valid share."""
    from edge.vision.render import colorize_depth

    if resize == "area":
        resized = cv2.resize(colorize_depth(depth), (352, 352), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(resized.transpose(2, 0, 1).astype(np.float32)[None] * np.float32(1 / 255))
    assert resize == "depth_mean"
    h, w = depth.shape
    k = max(1, round(w / 352))
    blocks = (h // k, k, w // k, k)
    d = depth.reshape(blocks).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)
    v = (depth > 0).reshape(blocks).mean(axis=(1, 3)).astype(np.float32)
    d_sum = cv2.resize(d, (352, 352), interpolation=cv2.INTER_LINEAR)
    share = cv2.resize(v, (352, 352), interpolation=cv2.INTER_LINEAR)
    mean = np.where(share > 0, d_sum / np.maximum(share, 1e-6), 0.0).astype(np.float32)
    colour = colorize_depth(mean).transpose(2, 0, 1).astype(np.float32) / np.float32(255)
    return np.asarray((colour * share)[None], np.float32)


def test_a_4_3_view_gives_what_it_gave_before_letterboxing(detector: DetectorROI) -> None:
    # Before letterboxing the input was a plain resize and the boxes a plain scale back.
    from edge.vision.detector.decode import postprocess
    from edge.vision.detector.spec import Letterbox, depth_to_input, letterbox_for

    rng = np.random.default_rng(34)
    view = render_views(random_scene(rng, cut=False), rng, angles_deg=[0.0])[0]
    for depth in (view.depth_m, np.ascontiguousarray(view.depth_m[::2, ::2])):
        h, w = depth.shape
        assert not letterbox_for(w, h).padded
        x = depth_to_input(depth, resize=detector.spec.resize)
        # A colour index may differ by one where a mean depth sits on a bin's edge: JET moves a
        # channel by 4/255 an index.
        assert np.abs(x - _plain_input(depth, detector.spec.resize)).max() <= 4 / 255 + 1e-6
        assert np.abs(x - _plain_input(depth, detector.spec.resize)).mean() < 1e-4
        outs = detector.run_raw(x)
        plain = Letterbox(w, h, 0, 0, w, h)
        dets = postprocess(
            outs, detector.spec, (h, w), detector.score_threshold, detector.nms_iou, letterbox=plain
        )
        assert detector.detect(depth) == dets and dets


def test_an_empty_belt_has_no_bag(detector: DetectorROI) -> None:
    assert detector.detect(np.zeros((480, 640), np.float32)) == []


@pytest.mark.parametrize(
    ("depth", "message"),
    [
        (
            np.zeros((90, 120), np.float32),
            r"depth image is 120×90; the detector bag_yolofastestv2.onnx was trained on 640×480 views "
            r"and takes views of 160×120 or more, another aspect ratio padded to 4:3 first "
            r'\(set the camera to 640×480, or vision.roi = "geometric"\)',
        ),
        (np.zeros((90, 159), np.float32), r"depth image is 159×90; .* views of 160×120 or more"),
        (np.zeros((119, 60), np.float32), r"depth image is 60×119; .* views of 160×120 or more"),
        (np.zeros((480, 640, 3), np.float32), r"depth image must be 2-D \(H, W\), got shape \(480, 640, 3\)"),
        (np.zeros((480, 640), np.uint16), r"depth image has dtype uint16; the detector expects float metres"),
        (
            np.full((480, 640), np.nan, np.float32),
            r"depth image contains NaN or infinite values; use 0 for no data",
        ),
        *(
            (np.where(np.eye(480, 640) > 0, bad, 0.7).astype(np.float32), r"contains NaN or infinite values")
            for bad in (np.nan, np.inf, -np.inf)
        ),
        ([[0.0] * 640] * 480, r"depth image must be a numpy array, got list"),
    ],
)
def test_bad_depth_is_refused(detector: DetectorROI, depth: object, message: str) -> None:
    with pytest.raises(DetectorInputError, match=message):
        detector.detect(depth)  # type: ignore[arg-type]


def test_missing_model_file_is_named(tmp_path: Path) -> None:
    path = tmp_path / "nope.onnx"
    with pytest.raises(DetectorModelError, match=rf"{path}: detector model file not found"):
        DetectorROI(path)


def test_corrupt_model_file_is_named(tmp_path: Path) -> None:
    path = tmp_path / "corrupt.onnx"
    path.write_bytes(default_model_path().read_bytes()[:5000])
    with pytest.raises(DetectorModelError, match=rf"{path}: not a loadable ONNX model"):
        DetectorROI(path)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"threads": 0}, "detector threads must be 1..64, got 0"),
        ({"score_threshold": 1.0}, r"detector score_threshold must be in \(0, 1\), got 1.0"),
        ({"nms_iou": 0.0}, r"detector nms_iou must be in \(0, 1\], got 0.0"),
    ],
)
def test_bad_settings_are_refused(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(DetectorModelError, match=message):
        DetectorROI(None, **kwargs)  # type: ignore[arg-type]


def _tiny_onnx(path: Path, input_shape: list[int], metadata: str | None) -> Path:
    onnx = pytest.importorskip("onnx", reason="building test models needs onnx")
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("Identity", ["images"], ["out"])],
        "tiny",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, input_shape)],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, input_shape)],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if metadata is not None:
        entry = model.metadata_props.add()
        entry.key, entry.value = "edge_detector", metadata
    onnx.save(model, str(path))
    return path


def test_model_without_metadata_is_refused(tmp_path: Path) -> None:
    path = _tiny_onnx(tmp_path / "plain.onnx", [1, 3, 352, 352], None)
    with pytest.raises(DetectorModelError, match=rf"{path}: no 'edge_detector' metadata"):
        DetectorROI(path)


def test_model_with_the_wrong_input_shape_is_refused(detector: DetectorROI, tmp_path: Path) -> None:
    path = _tiny_onnx(tmp_path / "small.onnx", [1, 3, 224, 224], detector.spec.to_json())
    with pytest.raises(
        DetectorModelError, match=r"small.onnx: input 'images' has shape \[1, 3, 224, 224\], expected"
    ):
        DetectorROI(path)


def test_model_with_the_wrong_outputs_is_refused(detector: DetectorROI, tmp_path: Path) -> None:
    path = _tiny_onnx(tmp_path / "id.onnx", [1, 3, 352, 352], detector.spec.to_json())
    with pytest.raises(
        DetectorModelError, match=r"id.onnx: outputs \[\[1, 3, 352, 352\]\] do not match grids"
    ):
        DetectorROI(path)


def test_detector_from_config_section(detector: DetectorROI) -> None:
    roi = detector_from_config(DetectorSection(score_threshold=0.6, threads=1))
    assert roi.score_threshold == 0.6 and roi.model_path == detector.model_path


def test_roi_stage_boxes_round_outward_and_keep_labels(detector: DetectorROI) -> None:
    from edge.vision.capture import D435I_640x480

    rng = np.random.default_rng(31)
    spec = random_scene(rng, cut=False)
    view = render_views(spec, rng, angles_deg=[0.0])[0]
    dets = detector.detect(view.depth_m)
    boxes = detector.boxes(view.depth_m, D435I_640x480, np.eye(4))
    assert detector.name == "detector"
    assert [(b.label, b.score) for b in boxes] == [(d.label, d.score) for d in dets]
    for b, d in zip(boxes, dets, strict=True):
        assert b.x0 <= d.x0 and b.y0 <= d.y0 and b.x1 >= d.x1 and b.y1 >= d.y1
    with pytest.raises(DetectorInputError, match=r"the intrinsics say \(480, 640\)"):
        detector.boxes(np.zeros((480, 600), np.float32), D435I_640x480, np.eye(4))
