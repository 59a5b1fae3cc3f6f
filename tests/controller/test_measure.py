"""The measurement worker: views prepared one by one during motion measure exactly like the whole
capture, and anything incomplete falls back to measuring the whole capture."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from edge.config import StationConfig, measure_settings
from edge.controller.measure import MeasureError, MeasureWorker
from edge.results import DimensionQuality, Evidence, Quality, ReasonCode, ResultStatus, measured_result
from edge.vision.capture import Capture, read_capture
from edge.vision.detector.decode import DetectorModelError
from edge.vision.pipeline import measure_capture

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]

FIXTURE = Path(__file__).parents[1] / "fixtures" / "capture-320"


def _cfg() -> StationConfig:
    # The rig the fixture was recorded on (tests/fixtures/capture-320/truth.json).
    return StationConfig.model_validate({"rig": {"radius_m": 0.5818, "axis_height_m": 0.0599}})


@pytest.mark.parametrize("kind", ["thread", "process"])
async def test_views_prepared_during_motion_measure_like_the_whole_capture(kind: str) -> None:
    cfg, cap = _cfg(), read_capture(FIXTURE)
    whole = measure_capture(cap, measure_settings(cfg))
    assert whole.status == "ok" and whole.dims is not None
    worker = MeasureWorker(cfg, kind)  # type: ignore[arg-type]
    await worker.start()
    try:
        from edge.vision.pipeline import capture_axis_height_m

        await worker.begin("bag-1", capture_axis_height_m(cap.frames, cfg.rig))
        for i, frame in enumerate(cap.frames):
            worker.add_view("bag-1", i, frame, cap.intrinsics)
        out = await worker.finish("bag-1", cap, 60)
    finally:
        await worker.aclose()
    assert worker.fallbacks == 0
    assert out.status is ResultStatus.OK
    assert (out.length_mm, out.width_mm, out.height_mm) == pytest.approx(
        (whole.dims.length_mm, whole.dims.width_mm, whole.dims.height_mm), abs=1e-9
    )
    assert out.finish_ms < out.worker_ms, "the per-view part ran before finish"
    assert out.quality == whole.dims.quality  # crosses the process boundary whole


def _measurement(status: str, reason: ReasonCode, dims: object | None) -> SimpleNamespace:
    """A scripted `edge.vision.pipeline.Measurement`: only what `_outcome` reads."""
    result = measured_result(ResultStatus(status), reason, "why", dims, "c")  # as Measurement.result does
    return SimpleNamespace(result=result, timings_ms={"fuse": 1.0})


def test_the_outcome_carries_the_quality_of_ok_results_and_of_rejections_that_measured() -> None:
    from edge.controller.measure_worker import _outcome

    quality = Quality(
        DimensionQuality(Evidence.SEEN_FACE, 1.0),
        DimensionQuality(Evidence.SEEN_FACE, 1.5),
        DimensionQuality(Evidence.MODEL, 9.0),
    )
    dims = SimpleNamespace(length_mm=600.0, width_mm=400.0, height_mm=150.0, volume_l=30.0, quality=quality)
    ok = _outcome(_measurement("ok", ReasonCode.NONE, dims), 10.0, 2.0)
    assert (ok.status, ok.length_mm, ok.quality) == (ResultStatus.OK, 600.0, quality)
    low = _outcome(_measurement("rejected", ReasonCode.LOW_CONFIDENCE, dims), 10.0, 2.0)
    assert (low.status, low.reason, low.length_mm, low.quality) == (
        ResultStatus.REJECTED, ReasonCode.LOW_CONFIDENCE, None, quality,
    )  # fmt: skip
    partial = _outcome(_measurement("rejected", ReasonCode.BAG_PARTIAL, None), 10.0, 2.0)
    assert (partial.reason, partial.quality) == (ReasonCode.BAG_PARTIAL, None)
    unscored = SimpleNamespace(length_mm=600.0, width_mm=400.0, height_mm=150.0, volume_l=30.0, quality=None)
    assert _outcome(_measurement("ok", ReasonCode.NONE, unscored), 1.0, 1.0).quality is None


async def test_a_missing_or_foreign_view_falls_back_to_the_whole_capture() -> None:
    cfg, cap = _cfg(), read_capture(FIXTURE)
    worker = MeasureWorker(cfg, "thread")
    await worker.start()
    try:
        await worker.begin("bag-1", cfg.rig.axis_height_m)
        worker.add_view("bag-1", 0, cap.frames[0], cap.intrinsics)
        worker.add_view("bag-2", 1, cap.frames[1], cap.intrinsics)  # another bag's key: not taken
        out = await worker.finish("bag-1", cap, 60)
        assert worker.fallbacks == 1 and out.status is ResultStatus.OK
        # A bad frame in a view: that view is not prepared, the whole capture reports it.
        await worker.begin("bag-3", cfg.rig.axis_height_m)
        broken = Capture(cap.intrinsics, [cap.frames[0]], path=Path("bag-3"))
        bad = cap.frames[0].__class__(cap.frames[0].angle_deg, cap.frames[0].depth_m[:10], None)
        worker.add_view("bag-3", 0, bad, cap.intrinsics)
        out = await worker.finish("bag-3", broken, 60)
        assert worker.fallbacks == 2
    finally:
        await worker.aclose()


def test_limit_arenas_sets_glibc_and_the_environment_workers_inherit(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from edge.controller.heap import limit_arenas

    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    applied = limit_arenas(2)
    import os

    assert os.environ["MALLOC_ARENA_MAX"] == "2"
    assert applied is sys.platform.startswith("linux")


def test_the_heap_trim_looks_the_c_library_up_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """`ctypes.util.find_library` runs ``ldconfig -p`` in a process of its own; a trim follows every bag."""
    import ctypes.util

    from edge.controller import heap

    looked_up: list[str] = []
    real = ctypes.util.find_library

    def find(name: str) -> str | None:
        looked_up.append(name)
        return real(name)

    heap._libc.cache_clear()
    monkeypatch.setattr(ctypes.util, "find_library", find)
    for _ in range(3):
        heap.trim_heap()
    assert looked_up == ["c"]


@pytest.mark.parametrize("kind", ["process", "thread"])
async def test_a_worker_that_cannot_load_the_model_names_it_and_stops(kind: str, tmp_path: Path) -> None:
    # The process worker loads the model in its initializer; the error must come back named, not as
    # a broken pool, and nothing may stay running.
    cfg = _cfg()
    cfg.vision.roi = "detector"
    cfg.vision.detector.model_path = str(tmp_path / "gone.onnx")
    worker = MeasureWorker(cfg, kind)  # type: ignore[arg-type]
    with pytest.raises(DetectorModelError, match=r"gone.onnx: detector model file not found"):
        await worker.start()
    assert repr(worker) == f"<MeasureWorker {kind} stopped>"
    with pytest.raises(MeasureError, match="the measurement worker is not running"):
        await worker.measure(read_capture(FIXTURE), 10)


async def test_starting_a_running_worker_does_nothing() -> None:
    worker = MeasureWorker(_cfg(), "thread")
    await worker.start()
    try:
        pool = worker._pool
        await worker.start()
        assert worker._pool is pool
    finally:
        await worker.aclose()


_STATION_THAT_DIES = """
import asyncio
from edge.config import StationConfig
from edge.controller.measure import MeasureWorker

async def main():
    worker = MeasureWorker(StationConfig(), "process")
    await worker.start()
    print(*worker._pool._processes, flush=True)
    await asyncio.sleep(120)

asyncio.run(main())
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")  # a zombie nobody reaps (pid 1 in a container) is dead


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_the_worker_process_dies_with_a_station_killed_minus_9() -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    station = subprocess.Popen([sys.executable, "-c", _STATION_THAT_DIES], stdout=subprocess.PIPE, text=True)
    try:
        assert station.stdout is not None
        worker = int(station.stdout.readline().split()[0])
        assert _alive(worker)
        os.kill(station.pid, signal.SIGKILL)
        station.wait(10)
        deadline = time.monotonic() + 5.0
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(worker), "a killed station left its measurement worker running"
    finally:
        station.kill()


_SHOW_WORKER = """
import asyncio, os
from edge.config import StationConfig
from edge.controller.measure import MeasureWorker

async def main():
    for policy in ("idle", "nice"):
        cycle = {"worker_threads": 1, "worker_nice": 7, "worker_policy": policy}
        worker = MeasureWorker(StationConfig.model_validate({"cycle": cycle}), "process")
        await worker.start()
        pid = next(iter(worker._pool._processes))
        env = dict(e.split("=", 1) for e in open(f"/proc/{pid}/environ").read().split("\\0") if "=" in e)
        nicer = os.getpriority(os.PRIO_PROCESS, pid) - os.getpriority(os.PRIO_PROCESS, 0)
        idle = os.sched_getscheduler(pid) == os.SCHED_IDLE
        print(env.get("OMP_NUM_THREADS"), env.get("OPENBLAS_NUM_THREADS"), nicer,
              os.environ.get("OMP_NUM_THREADS"), idle, os.sched_getscheduler(0) == os.SCHED_IDLE)
        await worker.aclose()

if __name__ == "__main__":
    asyncio.run(main())
"""


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="reads /proc")
def test_the_worker_process_runs_below_the_station_with_bounded_threads(tmp_path: Path) -> None:
    import subprocess
    import sys

    script = tmp_path / "show_worker.py"
    script.write_text(_SHOW_WORKER)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    idle, nice = (line.split() for line in out.stdout.splitlines())
    for omp, blas, nicer, station_omp, _, station_idle in (idle, nice):
        assert (omp, blas, nicer) == ("1", "1", "7"), "OpenMP/BLAS threads bounded, niced below the station"
        assert station_omp == "None", "the station's own environment is left as it was"
        assert station_idle == "False", "the station itself keeps its normal scheduling"
    assert idle[4] == "True", "worker_policy idle: SCHED_IDLE, which the waking loop preempts at once"
    assert nice[4] == "False", "worker_policy nice: nice alone"


def test_the_worker_leaves_the_station_a_core() -> None:
    import os

    from edge.controller.measure import worker_threads

    assert worker_threads(3) == 3
    assert worker_threads(None) == max(1, (os.cpu_count() or 1) - 1)


def test_the_worker_trims_its_heap_after_the_bag_is_released(monkeypatch: pytest.MonkeyPatch) -> None:
    # A trim while the bag's views and clouds are still referenced returns nothing: their pages are
    # freed after it and stay with the process (tens of MB per bag, docs/benchmarks.md, issue 16).
    import gc
    import weakref

    import edge.controller.measure_worker as measure
    import edge.vision.pipeline as pipeline
    from edge.vision.pipeline import capture_axis_height_m

    cfg, cap = _cfg(), read_capture(FIXTURE)
    made: list[weakref.ref[object]] = []
    live_at_trim: list[bool] = []
    real_finish, real_measure = pipeline.finish_measurement, pipeline.measure_capture

    def finish(*args: object, **kw: object) -> object:
        m = real_finish(*args, **kw)  # type: ignore[arg-type]
        made.append(weakref.ref(m))
        return m

    def whole(*args: object, **kw: object) -> object:
        m = real_measure(*args, **kw)  # type: ignore[arg-type]
        made.append(weakref.ref(m))
        return m

    def trim() -> None:
        gc.collect()
        live_at_trim.append(any(r() is not None for r in made) or measure._worker_bag is not None)

    monkeypatch.setattr(pipeline, "finish_measurement", finish)
    monkeypatch.setattr(pipeline, "measure_capture", whole)
    monkeypatch.setattr(measure, "trim_heap", trim)
    measure.init_worker(measure_settings(cfg))
    measure.begin_in_worker("bag-1", capture_axis_height_m(cap.frames, cfg.rig))
    for i, frame in enumerate(cap.frames):
        assert measure.add_view_in_worker("bag-1", i, frame, cap.intrinsics)[0]
    fused = measure.finish_in_worker("bag-1", len(cap.frames), cap.capture_id, cap.intrinsics)
    assert fused is not None and fused.status is ResultStatus.OK
    assert measure.measure_in_worker(cap).status is ResultStatus.OK
    assert len(made) == 2 and live_at_trim == [False, False], "trimmed while the measurement was alive"


def test_the_worker_warms_its_heap_once_a_bag_before_its_first_view(monkeypatch: pytest.MonkeyPatch) -> None:
    """The trim after a bag gave its pages back: the next bag's first view warms them again
    (`warm_heap`), before its stages, once; the views after it and the finish do not."""
    from edge.controller import measure_worker as measure
    from edge.vision import pipeline
    from edge.vision.pipeline import capture_axis_height_m

    cfg, cap = _cfg(), read_capture(FIXTURE)
    events: list[str] = []
    real = pipeline.prepare_view  # the worker imports it where it is used: watched here

    def prepare(*args: object, **kw: object) -> object:
        events.append(f"view {args[1]}")
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(pipeline, "prepare_view", prepare)
    monkeypatch.setattr(measure, "warm_heap", lambda: events.append("warm"))
    monkeypatch.setattr(measure, "trim_heap", lambda: events.append("trim"))
    measure.init_worker(measure_settings(cfg))
    for bag in ("bag-1", "bag-2"):
        measure.begin_in_worker(bag, capture_axis_height_m(cap.frames, cfg.rig))
        for i, frame in enumerate(cap.frames):
            assert measure.add_view_in_worker(bag, i, frame, cap.intrinsics)[0]
        assert measure.finish_in_worker(bag, len(cap.frames), cap.capture_id, cap.intrinsics) is not None
    one_bag = ["warm", "view 0", "view 1", "view 2", "trim"]
    assert events == one_bag + one_bag


async def test_the_worker_process_imports_the_pipeline_not_the_stations_config() -> None:
    # The parent hands the worker its MeasureSettings: no edge.config, no other room (issue 16).
    import asyncio

    worker = MeasureWorker(_cfg(), "process")
    await worker.start()
    try:
        assert worker._pool is not None
        loaded = await asyncio.get_running_loop().run_in_executor(
            worker._pool, eval, "sorted(m for m in __import__('sys').modules if m.startswith('edge'))"
        )
    finally:
        await worker.aclose()
    assert "edge.vision.pipeline" in loaded and "edge.controller.measure_worker" in loaded
    rooms = ("edge.motion", "edge.safety", "edge.fieldbus", "edge.gpio", "edge.fleet", "edge.maintenance")
    stations = [m for m in loaded if m in ("edge.config", "edge.controller.measure") or m.startswith(rooms)]
    assert stations == [], f"the worker imports {stations}"
