"""`edge bench pipeline`: one three-view capture measured again and again, timed per stage, in a
process set up as the station's measurement worker."""

from __future__ import annotations

import statistics
import time
from typing import Any, cast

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
    priority, measuring through the worker's own calls (its heap trimmed after each capture and warmed
    before the next one's first view, `edge.controller.measure_worker`).  The figure is then what the
    station's worker spends on a capture, and busy-waiting library threads do not count as pipeline
    time."""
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

    from edge.log import configure_logging

    configure_logging("warning", "json")  # as the worker: quiet, and on stderr, not in the --json output
    out = bench_pipeline(runs, seed, cfg, as_worker=True)
    out["worker_threads"] = int(os.environ["OMP_NUM_THREADS"])  # as the worker's libraries saw it
    return out


def _measure_as_station(
    capture: Capture, settings: MeasureSettings, roi: RoiStage
) -> tuple[Measurement, float, float]:
    """`measure_capture` in the order the station's worker runs it, in this process and not through
    the worker's calls (no heap trim or warming: `_measure_in_worker` has them): each view prepared
    on its own as it arrives (`prepare_views`), then `finish`; also the last view's time in its
    stages and the finish's, in ms."""
    prepared, noise = prepare_views(
        capture.intrinsics, capture.frames, iter(capture.frames), capture.extra, settings, roi
    )
    t0 = time.perf_counter()
    m = finish(capture.capture_id, capture.intrinsics, prepared, settings, roi, noise=noise)
    return m, sum(prepared[-1].timings_ms.values()), (time.perf_counter() - t0) * 1000.0


def _measure_in_worker(
    capture: Capture, settings: MeasureSettings, key: str
) -> tuple[Any, float, float, float]:
    """The capture through the worker's own calls, as the station makes them
    (`edge.controller.measure`): a bag begun, its views added one by one, then finished, with the
    worker's heap handling (warmed before the first view, trimmed after the bag).  The result, the
    last view's time in its stages, the finish's, and the heap's warming (the first view's call less
    its stages), in ms."""
    from edge.controller import measure_worker as w
    from edge.vision.pipeline import capture_axis_height_m

    w.begin_in_worker(key, capture_axis_height_m(capture.frames, settings.rig))
    warm_ms = 0.0
    for i, frame in enumerate(capture.frames):
        t0 = time.perf_counter()
        done, _, _ = w.add_view_in_worker(key, i, frame, capture.intrinsics)
        if not done:
            raise RuntimeError(f"the worker did not prepare view {i} of the bench's capture")
        if i == 0:
            warm_ms = (time.perf_counter() - t0) * 1000.0 - sum(w.prepared_view_timings(0).values())
    last_view_ms = sum(w.prepared_view_timings(len(capture.frames) - 1).values())
    res = w.finish_in_worker(key, len(capture.frames), capture.capture_id, capture.intrinsics)
    if res is None:
        raise RuntimeError("the worker did not finish the bench's capture")
    return res, last_view_ms, res.finish_ms, warm_ms


def bench_pipeline(
    runs: int = 15, seed: int = 7, cfg: StationConfig | None = None, as_worker: bool = False
) -> dict[str, Any]:
    """Median wall time per stage and in total, measuring one three-view capture ``runs`` times as the
    station does (`_measure_as_station`), and the process's CPU time per capture (every thread's).
    ``as_worker``: in this process set up as the station's worker (`init_worker`), through the
    worker's own calls (`_measure_in_worker`), its heap trimmed after each capture and warmed again
    before the next one's first view, as in the station.

    ``median_ms_after_last_view`` is what the station waits for once the last view is in: that view's
    own stages and everything after them, each timed (the earlier views are prepared while the rail
    moves on).  With the detector as ROI, ``median_ms_detect_network`` is its ONNX Runtime call and
    ``median_ms_detect_beyond_network`` the rest of the detect stage, as the stage runs: the depth
    check, the input, decoding and NMS, and the boxes (the detector runs on the top view only, so
    one network run a capture).  ``as_worker`` adds ``median_ms_heap_warm``: the heap's warming before
    the first view, during motion, in no stage and not in ``total``, but in ``wall``."""
    cfg = cfg or StationConfig()
    rng = np.random.default_rng(seed)
    spec = random_scene(rng, cut=False)
    capture = simulate_capture(spec, rng)
    settings = measure_settings(cfg)
    from edge.vision.roi import make_roi

    if as_worker:
        from edge.controller import measure_worker as w

        w.init_worker(settings)  # as the station's worker process: its ROI stage and heap settings
        w.warm()  # raises the ROI stage's load error, as the station's start does
        roi = cast(RoiStage, w.worker_roi())
    else:
        roi = make_roi(settings.vision)  # loaded once, as the worker holds it
    reference = measure_capture(capture, settings, roi).result  # warm-up: imports, allocator, caches
    per_stage: dict[str, list[float]] = {}
    after_last: list[float] = []
    for run in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        if as_worker:
            got, last_view_ms, finish_ms, warm_ms = _measure_in_worker(capture, settings, f"bench-{run}")
            per_stage.setdefault("heap_warm", []).append(warm_ms)
            result, timings = got.bag_result(), got.timings_ms
        else:
            measured, last_view_ms, finish_ms = _measure_as_station(capture, settings, roi)
            result, timings = measured.result, measured.timings_ms
        wall = (time.perf_counter() - t0) * 1000.0
        if result != reference:
            raise RuntimeError("the station's view-by-view path measured otherwise than measure_capture")
        per_stage.setdefault("cpu", []).append((time.process_time() - c0) * 1000.0)
        for k, v in timings.items():
            per_stage.setdefault(k, []).append(v)
        per_stage.setdefault("wall", []).append(wall)
        per_stage.setdefault("last_view", []).append(last_view_ms)
        per_stage.setdefault("finish", []).append(finish_ms)
        network_ms = getattr(roi, "last_network_ms", None)
        if "detect" in timings and network_ms is not None:
            per_stage.setdefault("detect_network", []).append(network_ms)
            per_stage.setdefault("detect_beyond_network", []).append(timings["detect"] - network_ms)
        after_last.append(last_view_ms + finish_ms)
    out: dict[str, Any] = {"runs": runs, "frames": len(capture.frames), "status": result.status}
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
