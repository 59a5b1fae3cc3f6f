"""Measure the detector: mAP@0.5 on held-out simulated views, and latency in ONNX Runtime and torch.

The held-out views come from a seed no training run uses (training renders from its seed and
seed + 1 000 003), so the figure is never measured on a training image.
"""

from __future__ import annotations

import importlib.util
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.machine import machine_info, package_version
from edge.vision.detector.dataset import (
    HELDOUT_SEED,
    label_boxes_to_array,
    scene_angles_deg,
    scene_variant,
    variant_rng,
    with_variant,
)
from edge.vision.detector.infer import DetectorROI, nchwc_path
from edge.vision.detector.metrics import mean_ap
from edge.vision.detector.spec import CLASSES, depth_to_input

MAP_SCORE_THRESHOLD = 0.001


@dataclass(frozen=True)
class HeldoutView:
    depth_m: NDArray[np.float32]
    boxes: NDArray[np.float32]  # (N, 5) class id, x0, y0, x1, y1 in image pixels
    angle_deg: float


def render_heldout(
    n_images: int,
    seed: int = HELDOUT_SEED,
    cut_fraction: float = 0.3,
    artefact_fraction: float = 0.0,
    wide_fraction: float = 0.0,
) -> list[HeldoutView]:
    """``n_images`` simulated views drawn like the training data, from their own seed.

    With ``artefact_fraction`` (``wide_fraction``) of the scenes given real stereo artefacts (a 16:9
    camera) as `edge.vision.detector.dataset.render_sim_dataset` draws them.  Artefacts alone leave
    the scenes as they are, so ``artefact_fraction=1`` is the standard set with artefacts added."""
    from edge.vision.sim import random_scene, render_views  # type: ignore[import-untyped,unused-ignore]

    rng = np.random.default_rng(seed)
    variants = variant_rng(seed)
    views: list[HeldoutView] = []
    while len(views) < n_images:
        cut: bool | None = True if rng.random() < cut_fraction else None
        spec = random_scene(rng, cut=cut)
        spec = with_variant(spec, *scene_variant(variants, artefact_fraction, wide_fraction))
        for v in render_views(spec, rng, angles_deg=scene_angles_deg(rng, cut)):
            if len(views) < n_images:
                views.append(HeldoutView(v.depth_m, label_boxes_to_array(v.boxes), float(v.angle_deg)))
    return views


def median_ms(fn: Callable[[], object], runs: int, warmup: int = 10) -> float:
    """Median wall time of ``fn`` in milliseconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1000.0


def _network_ms(roi: DetectorROI, tensor: NDArray[np.float32], runs: int) -> float:
    """Median ms of the network alone (ONNX Runtime session run) on one prepared input."""
    return median_ms(lambda: roi.run_raw(tensor), runs)


def torch_available() -> bool:
    return importlib.util.find_spec("torch") is not None


def torch_eager_ms(
    tensor: NDArray[np.float32], threads: int, runs: int, checkpoint: Path | None
) -> tuple[float, str]:
    """Median ms of the same architecture in PyTorch eager (inference mode), and which weights it ran."""
    import torch

    from edge.vision.detector.model import YoloFastestV2

    torch.set_num_threads(threads)
    model = YoloFastestV2()
    weights = "random init (same architecture; latency does not depend on the weights)"
    if checkpoint is not None:
        model.load_state_dict(torch.load(checkpoint, weights_only=True)["model"])
        weights = str(checkpoint)
    model.eval()
    model.export = True
    x = torch.from_numpy(tensor)
    with torch.inference_mode():
        ms = median_ms(lambda: model(x), runs)
    return ms, weights


def _by_graph(
    detector: DetectorROI,
    views: list[HeldoutView],
    truths: list[NDArray[np.float32]],
    tensor: NDArray[np.float32],
    runs: int,
) -> tuple[dict[str, float], dict[str, float], dict[str, float]]:
    """mAP@0.5 and the network's median ms for each graph of the model (the station's first, then the
    other if its file is there), and the station's graph's AP per class."""
    map_by_graph: dict[str, float] = {}
    ms_by_graph: dict[str, float] = {}
    per_class: dict[str, float] = {}
    for graph in dict.fromkeys((detector.graph, "plain", "nchwc")):
        if graph == "nchwc" and not nchwc_path(detector.model_path).is_file():
            continue
        low = DetectorROI(
            detector.model_path, threads=detector.threads, score_threshold=MAP_SCORE_THRESHOLD, graph=graph
        )
        preds = []
        for v in views:
            dets = low.detect(v.depth_m)
            preds.append(
                np.asarray(
                    [[CLASSES.index(d.label), d.score, d.x0, d.y0, d.x1, d.y1] for d in dets], np.float32
                ).reshape(-1, 6)
            )
        map_by_graph[graph], classes_ap = mean_ap(preds, truths, CLASSES)
        if graph == detector.graph:
            per_class = classes_ap
        ms_by_graph[graph] = _network_ms(detector if graph == detector.graph else low, tensor, runs)
    return map_by_graph, ms_by_graph, per_class


def bench_detector(
    detector: DetectorROI,
    *,
    n_images: int = 300,
    seed: int = HELDOUT_SEED,
    runs: int = 200,
    with_torch: bool = True,
    checkpoint: Path | None = None,
    artefact_fraction: float = 0.0,
    wide_fraction: float = 0.0,
) -> dict[str, Any]:
    """The figures `edge bench detector` reports (JSON-ready)."""
    machine = machine_info()  # before the run: its load average says whether the machine was quiet
    views = render_heldout(n_images, seed, artefact_fraction=artefact_fraction, wide_fraction=wide_fraction)
    truths = [v.boxes for v in views]
    frame = views[0].depth_m
    tensor = depth_to_input(
        frame, detector.spec.input_size_px, detector.spec.training_aspect, detector.spec.resize
    )
    map_by_graph, ms_by_graph, per_class = _by_graph(detector, views, truths, tensor, runs)
    ort_ms = ms_by_graph[detector.graph]
    detect_ms = median_ms(lambda: detector.detect(frame), runs)
    result: dict[str, Any] = {
        "map50": round(map_by_graph[detector.graph], 5),
        "ap50_per_class": {k: round(v, 5) for k, v in per_class.items()},
        "graph": detector.graph,
        "map50_by_graph": {k: round(v, 5) for k, v in map_by_graph.items()},
        "ort_ms_median_by_graph": {k: round(v, 3) for k, v in ms_by_graph.items()},
        "heldout_images": len(views),
        "heldout_boxes": {
            c: int(sum(int(np.sum(t[:, 0] == i)) for t in truths)) for i, c in enumerate(CLASSES)
        },
        "heldout_seed": seed,
        "heldout_artefact_fraction": artefact_fraction,
        "heldout_wide_fraction": wide_fraction,
        "ort_ms_median": round(ort_ms, 3),
        "detect_ms_median": round(detect_ms, 3),
        "threads": detector.threads,
        "model": str(detector.model_path),
        "model_bytes": detector.model_path.stat().st_size,
        "graph_file": str(detector.graph_path),
        "graph_bytes": detector.graph_path.stat().st_size,
        "machine": machine,
        "onnxruntime": package_version("onnxruntime"),
    }
    if with_torch and torch_available():
        torch_ms, weights = torch_eager_ms(tensor, detector.threads, runs, checkpoint)
        result["torch_ms_median"] = round(torch_ms, 3)
        result["torch_weights"] = weights
        result["torch"] = package_version("torch")
        result["speedup_vs_torch"] = round(torch_ms / ort_ms, 2)
    return result
