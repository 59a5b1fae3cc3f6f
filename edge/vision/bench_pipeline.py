"""`edge bench pipeline`: one three-view capture measured again and again, timed per stage, in a
process set up as the station's measurement worker."""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from edge.config import StationConfig, measure_settings
from edge.vision.capture import Capture
from edge.vision.config import MeasureSettings
from edge.vision.frames import RoiStage
from edge.vision.measurement import Measurement
from edge.vision.pipeline import finish, measure_capture, prepare_views
from edge.vision.sim import random_scene, simulate_capture


def bench_pipeline_as_worker(
    runs: int = 15, seed: int = 7, cfg: StationConfig | None = None
) -> dict[str, Any]:
    """`bench_pipeline` in a process set up as the station's measurement worker is: its OpenMP, BLAS
    and OpenCV threads bounded to `cycle.worker_threads` (default: the cores less one), at normal
    priority.  The figure is then what the station's worker spends on a capture, and busy-waiting
    library threads do not count as pipeline time."""
    import multiprocessing

    from edge.controller.measure import thread_limits

    cfg = cfg or StationConfig()
    with (
        thread_limits("process", cfg.cycle.worker_threads),
        multiprocessing.get_context("spawn").Pool(1) as pool,
    ):
        out: dict[str, Any] = pool.apply(_pipeline_in_worker, (runs, seed, cfg))
    return out


def _pipeline_in_worker(runs: int, seed: int, cfg: StationConfig) -> dict[str, Any]:
    import os

    from edge.controller.heap import keep_freed_heap
    from edge.log import configure_logging

    configure_logging("warning", "json")  # as the worker: quiet, and on stderr, not in the --json output
    keep_freed_heap()  # as the worker does (`edge.controller.measure`)
    out = bench_pipeline(runs, seed, cfg)
    out["worker_threads"] = int(os.environ["OMP_NUM_THREADS"])  # as the worker's libraries saw it
    return out


def _measure_as_station(
    capture: Capture, settings: MeasureSettings, roi: RoiStage
) -> tuple[Measurement, float, float]:
    """`measure_capture` as the station's worker runs it (`edge.controller.measure_worker`): each view
    prepared on its own as it arrives (`prepare_views`), then `finish`; also the last view's time in
    its stages and the finish's, in ms."""
    prepared, noise = prepare_views(
        capture.intrinsics, capture.frames, iter(capture.frames), capture.extra, settings, roi
    )
    t0 = time.perf_counter()
    m = finish(capture.capture_id, capture.intrinsics, prepared, settings, roi, noise=noise)
    return m, sum(prepared[-1].timings_ms.values()), (time.perf_counter() - t0) * 1000.0


def bench_pipeline(runs: int = 15, seed: int = 7, cfg: StationConfig | None = None) -> dict[str, Any]:
    """Median wall time per stage and in total, measuring one three-view capture ``runs`` times as the
    station does (`_measure_as_station`), and the process's CPU time per capture (every thread's).

    ``median_ms_after_last_view`` is what the station waits for once the last view is in: that view's
    own stages and everything after them, each timed (the earlier views are prepared while the rail
    moves on).  With the detector as ROI, ``median_ms_detect_network`` is its ONNX Runtime call and
    ``median_ms_detect_beyond_network`` the rest of the detect stage, as the stage runs: the depth
    check, the input, decoding and NMS, and the boxes (the detector runs on the top view only, so
    one network run a capture)."""
    cfg = cfg or StationConfig()
    rng = np.random.default_rng(seed)
    spec = random_scene(rng, cut=False)
    capture = simulate_capture(spec, rng)
    settings = measure_settings(cfg)
    from edge.vision.roi import make_roi

    roi = make_roi(settings.vision)  # loaded once, as the worker holds it
    reference = measure_capture(capture, settings, roi)  # warm-up: imports, allocator, caches
    per_stage: dict[str, list[float]] = {}
    after_last: list[float] = []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        m, last_view_ms, finish_ms = _measure_as_station(capture, settings, roi)
        wall = (time.perf_counter() - t0) * 1000.0
        if m.dims != reference.dims or m.status != reference.status:
            raise RuntimeError("the station's view-by-view path measured otherwise than measure_capture")
        per_stage.setdefault("cpu", []).append((time.process_time() - c0) * 1000.0)
        for k, v in m.timings_ms.items():
            per_stage.setdefault(k, []).append(v)
        per_stage.setdefault("wall", []).append(wall)
        per_stage.setdefault("last_view", []).append(last_view_ms)
        per_stage.setdefault("finish", []).append(finish_ms)
        network_ms = getattr(roi, "last_network_ms", None)
        if "detect" in m.timings_ms and network_ms is not None:
            per_stage.setdefault("detect_network", []).append(network_ms)
            per_stage.setdefault("detect_beyond_network", []).append(m.timings_ms["detect"] - network_ms)
        after_last.append(last_view_ms + finish_ms)
    out: dict[str, Any] = {"runs": runs, "frames": len(capture.frames), "status": m.status}
    for stage, samples in per_stage.items():
        out[f"median_ms_{stage}"] = round(statistics.median(samples), 2)
    out["p90_ms_total"] = round(float(np.percentile(per_stage["total"], 90)), 2)
    per_view = [k for k in PER_VIEW_STAGES if k in per_stage]
    n = len(per_stage["total"])
    pv = [sum(per_stage[k][i] for k in per_view) for i in range(n)]
    out["median_ms_per_view_stages"] = round(statistics.median(pv), 2)
    out["median_ms_after_last_view"] = round(statistics.median(after_last), 2)
    return out


#: Stages `edge.vision.pipeline.prepare_view` runs, one view at a time.
PER_VIEW_STAGES = ("validate", "roi", "detect", "deproject", "refine")
