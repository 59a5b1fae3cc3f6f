"""The measurement worker's side of `edge.controller.measure`: what runs in the worker process.

It imports the pipeline's sections and stages only (`edge.vision`), not the station's config or
its other rooms: the parent passes the `MeasureSettings` the pipeline reads, so the worker process
never loads `edge.config`, motion, safety or the fieldbus (~3 MB less resident, issue 16).
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

from edge.controller.heap import keep_freed_heap, trim_heap, warm_heap
from edge.errors import EdgeError
from edge.results import BagResult
from edge.vision.capture import Capture, CaptureFrame, Intrinsics
from edge.vision.config import MeasureSettings
from edge.workers import ignore_interrupts

if TYPE_CHECKING:
    from edge.vision.measurement import Measurement


@dataclass(frozen=True)
class WorkerResult(BagResult):
    """A `Measurement`'s `BagResult` with the worker's time on it: what crosses the process boundary
    (small, so cheaply), and the benchmarks' measure and finish times."""

    timings_ms: dict[str, float] = field(default_factory=dict, compare=False)
    worker_ms: float = 0.0  # all the worker's time on this bag, views prepared during motion included
    finish_ms: float = 0.0  # the part after the last view was captured

    def bag_result(self) -> BagResult:
        """The `BagResult` alone, without the worker's times."""
        return BagResult(**_result_fields(self))


def _result_fields(result: BagResult) -> dict[str, Any]:
    return {f.name: getattr(result, f.name) for f in fields(BagResult)}


_worker_settings: MeasureSettings | None = None
_worker_roi: object | None = None
_worker_error: EdgeError | None = None  # why the ROI stage would not load; `warm` reports it


def die_with_parent(parent_pid: int) -> None:
    """End this (worker) process when ``parent_pid`` dies, even by SIGKILL: the kernel's parent-death
    signal on Linux, and a thread watching the parent elsewhere (and for a parent that died before the
    signal was armed).  Without it a station killed -9 leaves its worker (over 100 MB) behind for good."""
    import os
    import signal
    import sys
    import threading

    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(3)

    if os.getppid() != parent_pid:
        os._exit(3)
    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def yield_to_station(nice: int, policy: str) -> None:
    """Run this (worker) process below the station's shell, so the PLC's Modbus never waits for a
    measurement: ``nice`` lower, and with ``policy`` "idle" under SCHED_IDLE (Linux), which a
    waking normal task preempts at once; under nice alone the loop's wakeup can wait for the rest of
    the worker's time slice, ~5 ms at p99 on 2 cores (docs/benchmarks.md)."""
    if nice:
        with contextlib.suppress(OSError, AttributeError):
            os.nice(nice)
    if policy == "idle":
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def init_worker(
    settings: MeasureSettings, parent_pid: int | None = None, nice: int = 0, policy: str = "nice"
) -> None:
    """The worker's initializer: the settings and the ROI stage it measures with (an ROI stage that
    will not load is kept, for `warm` to report by name)."""
    global _worker_settings, _worker_roi, _worker_error
    from edge.log import configure_logging
    from edge.vision.roi import make_roi

    if parent_pid is not None:  # a worker process, not the station's own thread
        ignore_interrupts()
        die_with_parent(parent_pid)
    yield_to_station(nice, policy)

    configure_logging("warning", "json")  # the station logs the outcome; the worker stays quiet
    keep_freed_heap()  # each stage's temporaries reuse the heap; it is handed back after each bag
    # and warmed again before the next bag's first view (`add_view_in_worker`)
    _worker_settings, _worker_roi, _worker_error = settings, None, None
    try:
        _worker_roi = make_roi(settings.vision)
    except EdgeError as exc:  # raised from an initializer it would only break the pool, unnamed
        _worker_error = exc


def warm() -> bool:
    """Import the pipeline now, not on the first bag; the ROI stage's load error if it had one."""
    if _worker_error is not None:
        raise _worker_error
    import edge.vision.pipeline  # noqa: F401  (import OpenCV and the stages now, not on the first bag)

    return True


@dataclass
class _Bag:
    key: str
    axis_height_m: float
    views: dict[int, object] = field(default_factory=dict)  # index -> PreparedView
    worker_ms: float = 0.0
    heap_warmed: bool = False  # `warm_heap` ran for this bag


_worker_bag: _Bag | None = None


def begin_in_worker(key: str, axis_height_m: float) -> None:
    """A new bag: forget any other bag's views (a cycle that ended early leaves them behind)."""
    global _worker_bag
    _worker_bag = _Bag(key, axis_height_m)


def add_view_in_worker(
    key: str, index: int, frame: CaptureFrame, intrinsics: Intrinsics
) -> tuple[bool, float, float]:
    """Run one view's per-view stages: (done, wall-clock start, end).  Not done: the bag is then
    measured whole.

    Before a bag's first view, the heap is warmed (`warm_heap`), while the rail moves to the next
    view: the trim after the last bag gave its pages back, and the bag's stages, its finish above all,
    would fault each one in again.  That is the worker's time (it is in the wall-clock span) but not
    the measurement's (``worker_ms``), and the station does not wait for it (`MeasureWorker.add_view`)."""
    from edge.vision.pipeline import prepare_view, top_view_angle_deg

    wall0 = time.time()
    bag = _worker_bag
    if bag is None or bag.key != key or _worker_settings is None:
        return False, wall0, wall0
    if not bag.heap_warmed:
        bag.heap_warmed = True
        warm_heap()
    t0 = time.perf_counter()
    try:
        top = frame.angle_deg == top_view_angle_deg(_worker_settings.rig.angles_deg)
        bag.views[index] = prepare_view(
            frame,
            index,
            intrinsics,
            _worker_settings,
            _worker_roi,  # type: ignore[arg-type]
            bag.axis_height_m,
            detect=top,
        )
    except EdgeError:
        return False, wall0, time.time()  # measure_capture reports the bad frame the documented way
    finally:
        bag.worker_ms += (time.perf_counter() - t0) * 1000.0
    return True, wall0, time.time()


def worker_roi() -> object | None:
    """The ROI stage this worker measures with (`init_worker` loaded it), for `edge bench pipeline`."""
    return _worker_roi


def prepared_view_timings(index: int) -> dict[str, float]:
    """The per-view stage times of view ``index`` of the bag being prepared (empty if it is not), for
    `edge bench pipeline`."""
    view = _worker_bag.views.get(index) if _worker_bag is not None else None
    return dict(getattr(view, "timings_ms", {}))


def finish_in_worker(key: str, count: int, capture_id: str, intrinsics: Intrinsics) -> WorkerResult | None:
    """Fuse the bag's prepared views 0..count-1, or None if any is missing."""
    try:
        return _finish(key, count, capture_id, intrinsics)
    finally:
        trim_heap()  # the bag's views and clouds are released by now: their pages go back


def _finish(key: str, count: int, capture_id: str, intrinsics: Intrinsics) -> WorkerResult | None:
    from edge.vision.pipeline import finish_measurement

    global _worker_bag
    bag, _worker_bag = _worker_bag, None
    if bag is None or bag.key != key or sorted(bag.views) != list(range(count)) or _worker_settings is None:
        return None
    t0 = time.perf_counter()
    views = [bag.views[i] for i in range(count)]
    m = finish_measurement(capture_id, intrinsics, views, _worker_settings, _worker_roi)  # type: ignore[arg-type]
    finish_ms = (time.perf_counter() - t0) * 1000.0
    return _outcome(m, bag.worker_ms + finish_ms, finish_ms)


def measure_in_worker(capture: Capture) -> WorkerResult:
    """The worker's job: one capture in, its `WorkerResult` out (never raises for bad content)."""
    try:
        return _measure(capture)
    finally:
        trim_heap()  # after the measurement is released, as in `finish_in_worker`


def _measure(capture: Capture) -> WorkerResult:
    from edge.vision.pipeline import measure_capture

    assert _worker_settings is not None, "worker not initialised"
    t0 = time.perf_counter()
    m = measure_capture(capture, _worker_settings, _worker_roi)  # type: ignore[arg-type]
    ms = (time.perf_counter() - t0) * 1000.0
    return _outcome(m, ms, ms)


def _outcome(m: Measurement, worker_ms: float, finish_ms: float) -> WorkerResult:
    """The measurement's `BagResult` with the worker's time on it."""
    parts = _result_fields(m.result)
    return WorkerResult(**parts, timings_ms=m.timings_ms, worker_ms=worker_ms, finish_ms=finish_ms)


__all__ = [
    "WorkerResult",
    "add_view_in_worker",
    "begin_in_worker",
    "die_with_parent",
    "finish_in_worker",
    "init_worker",
    "measure_in_worker",
    "prepared_view_timings",
    "warm",
    "worker_roi",
]
