"""Run the measurement away from the event loop, so Modbus and OPC UA keep answering meanwhile.

A worker process is the default: the pipeline holds the GIL in stretches (Python between the
numpy/open3d calls), and in a thread those stretches land on the event loop's latency (see
docs/benchmarks.md, "Station").  The process is started (and the pipeline imported and warmed)
once, at station start, not on the first bag.

Views are measured as they arrive: `add_view` runs a view's per-view stages (validate, ROI,
deproject, level) in the worker while the rail moves to the next angle, and `finish` fuses them
after the last capture, so only the fusion is left between the last view and the result.  The
worker keeps the prepared views of the one bag in hand; if they are incomplete (a worker that was
replaced, a view that failed) `finish` measures the whole capture instead.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import multiprocessing
import os
from collections import deque
from collections.abc import Awaitable, Iterator
from typing import Literal

from edge.config import StationConfig, measure_settings
from edge.controller.measure_worker import (
    WorkerResult,
    add_view_in_worker,
    begin_in_worker,
    finish_in_worker,
    init_worker,
    measure_in_worker,
    warm,
)
from edge.errors import EdgeError
from edge.log import get_logger
from edge.vision.capture import Capture, CaptureFrame, Intrinsics
from edge.workers import interrupts_ignored

log = get_logger("measure")


class MeasureError(EdgeError, RuntimeError):
    """The measurement worker died or timed out."""


#: The thread pools the worker's libraries size from the environment: OpenMP (Open3D), OpenBLAS and
#: MKL (numpy), and OpenCV's own.
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")


def worker_threads(configured: int | None) -> int:
    """The worker's thread count: as configured, else one less than the cores (at least 1), so the
    station's event loop always has a core of its own."""
    return configured if configured is not None else max(1, (os.cpu_count() or 1) - 1)


@contextlib.contextmanager
def thread_limits(kind: str, configured: int | None) -> Iterator[None]:
    """The worker-thread environment while a worker process is spawned (the station's own untouched)."""
    if kind != "process":
        yield
        return
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(dict.fromkeys(THREAD_ENV, str(worker_threads(configured))))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class MeasureWorker:
    """One measurement at a time in a worker process or thread."""

    def __init__(self, cfg: StationConfig, kind: Literal["process", "thread"] = "process") -> None:
        self.cfg = cfg
        self.kind = kind
        self._pool: concurrent.futures.Executor | None = None
        self._pending: list[asyncio.Future[tuple[bool, float, float]]] = []
        # When the worker prepared views (wall clock), for benchmarks: the last few hundred.
        self.busy_windows: deque[tuple[float, float]] = deque(maxlen=300)
        self.fallbacks = 0  # bags measured whole because their prepared views were incomplete

    def __repr__(self) -> str:
        return f"<MeasureWorker {self.kind} {'running' if self._pool else 'stopped'}>"

    async def start(self) -> None:
        """Start the worker and load its ROI stage; a model that will not load raises its own error
        (naming the file) and leaves nothing running.  Starting a running worker does nothing, so an
        assembly may start it first, before the parts that a bad model should not open."""
        if self._pool is not None:
            return
        if self.kind == "process":
            # spawn, not fork: the parent runs an event loop and library threads a fork would copy.
            ctx = multiprocessing.get_context("spawn")
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=1,
                mp_context=ctx,
                initializer=init_worker,
                initargs=(
                    measure_settings(self.cfg),
                    os.getpid(),
                    self.cfg.cycle.worker_nice,
                    self.cfg.cycle.worker_policy,
                ),
            )
        else:
            init_worker(measure_settings(self.cfg))
            self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="measure")
        loop = asyncio.get_running_loop()
        try:
            # The worker is spawned at this first call, with its thread limits in its environment
            # (OpenBLAS and OpenMP read them once, at import, before any initializer could).
            with thread_limits(self.kind, self.cfg.cycle.worker_threads), interrupts_ignored():
                warming = loop.run_in_executor(self._pool, warm)  # SIGINT: see edge.workers
            await warming
        except EdgeError:
            await self.aclose()
            raise
        except concurrent.futures.BrokenExecutor:
            # The worker process died while starting (it logs why on stderr); the station must not start.
            await self.aclose()
            raise MeasureError(
                f"the measurement worker ({self.kind}) did not start; its error is logged above"
            ) from None

    async def measure(self, capture: Capture, timeout_s: float) -> WorkerResult:
        if self._pool is None:
            raise MeasureError("the measurement worker is not running")
        loop = asyncio.get_running_loop()
        outcome = await self._guarded(loop.run_in_executor(self._pool, measure_in_worker, capture), timeout_s)
        assert outcome is not None
        return outcome

    async def _guarded(self, work: Awaitable[WorkerResult | None], timeout_s: float) -> WorkerResult | None:
        """``work`` within the timeout; a crashed worker is replaced so the next bag is measured again."""
        try:
            async with asyncio.timeout(timeout_s):
                return await work
        except TimeoutError:
            raise MeasureError(f"measurement took longer than {timeout_s:g} s") from None
        except concurrent.futures.BrokenExecutor as exc:
            await self.aclose()
            await self.start()
            raise MeasureError(f"the measurement worker died ({exc})") from exc

    async def begin(self, key: str, axis_height_m: float) -> None:
        """Start a bag whose views will follow one by one (`add_view`)."""
        self._pending = []
        if self._pool is not None:
            await asyncio.get_running_loop().run_in_executor(self._pool, begin_in_worker, key, axis_height_m)

    def add_view(self, key: str, index: int, frame: CaptureFrame, intrinsics: Intrinsics) -> None:
        """Queue view ``index`` for its per-view stages and return at once (they run during motion)."""
        if self._pool is None:
            return
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(self._pool, add_view_in_worker, key, index, frame, intrinsics)
        self._pending.append(fut)

    async def finish(self, key: str, capture: Capture, timeout_s: float) -> WorkerResult:
        """The bag's result from its prepared views; the whole capture is measured if any is missing."""
        if self._pool is None:
            raise MeasureError("the measurement worker is not running")
        pending, self._pending = self._pending, []
        loop = asyncio.get_running_loop()

        async def fused() -> WorkerResult | None:
            done = await asyncio.gather(*pending, return_exceptions=True)
            for r in done:
                if isinstance(r, tuple):
                    self.busy_windows.append((r[1], r[2]))
            if not all(isinstance(r, tuple) and r[0] for r in done):
                return None
            assert self._pool is not None
            return await loop.run_in_executor(
                self._pool, finish_in_worker, key, len(capture.frames), capture.capture_id, capture.intrinsics
            )

        outcome = await self._guarded(fused(), timeout_s)
        if outcome is not None:
            return outcome
        self.fallbacks += 1
        log.warning("measure_whole_capture", why="views prepared during motion are incomplete", bag=key)
        return await self.measure(capture, timeout_s)

    async def aclose(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            await asyncio.get_running_loop().run_in_executor(
                None, lambda: pool.shutdown(wait=True, cancel_futures=True)
            )


__all__ = ["THREAD_ENV", "MeasureError", "MeasureWorker", "WorkerResult", "worker_threads"]
