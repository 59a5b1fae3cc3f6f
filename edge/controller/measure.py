"""Run the measurement away from the event loop, so Modbus and OPC UA keep answering meanwhile.

A worker process is the default: the pipeline holds the GIL in stretches (Python between the
numpy/open3d calls), and in a thread those stretches land on the event loop's latency (see
docs/benchmarks.md, "Station").  The process is started (and the pipeline imported and warmed)
once, at station start, not on the first bag.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import multiprocessing
import time
from dataclasses import dataclass, field
from typing import Literal

from edge.config import StationConfig
from edge.errors import EdgeError
from edge.results import ReasonCode, ResultStatus
from edge.vision.capture import Capture

_STATUS = {"ok": ResultStatus.OK, "rejected": ResultStatus.REJECTED, "error": ResultStatus.FAILED}


class MeasureError(EdgeError, RuntimeError):
    """The measurement worker died or timed out."""


@dataclass(frozen=True)
class MeasureOutcome:
    """What the station needs from a `Measurement` (small, so it crosses the process boundary cheaply)."""

    status: ResultStatus
    reason: ReasonCode
    message: str
    length_mm: float | None = None
    width_mm: float | None = None
    height_mm: float | None = None
    volume_l: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    worker_ms: float = 0.0


_worker_cfg: StationConfig | None = None
_worker_roi: object | None = None


def _init_worker(cfg: StationConfig) -> None:
    global _worker_cfg, _worker_roi
    from edge.log import configure_logging
    from edge.vision.roi import make_roi

    configure_logging("warning", "json")  # the station logs the outcome; the worker stays quiet
    _worker_cfg = cfg
    _worker_roi = make_roi(cfg)


def _warm() -> bool:
    import edge.vision.pipeline  # noqa: F401  (import open3d/cv2 now, not on the first bag)

    return True


def measure_in_worker(capture: Capture) -> MeasureOutcome:
    """The worker's job: one capture in, a `MeasureOutcome` out (never raises for bad content)."""
    from edge.vision.pipeline import measure_capture

    assert _worker_cfg is not None, "worker not initialised"
    t0 = time.perf_counter()
    m = measure_capture(capture, _worker_cfg, _worker_roi)  # type: ignore[arg-type]
    ms = (time.perf_counter() - t0) * 1000.0
    from edge.controller.heap import trim_heap

    trim_heap()
    status = _STATUS[m.status]
    if status is ResultStatus.OK and m.dims is not None:
        d = m.dims
        return MeasureOutcome(
            status, ReasonCode.NONE, "", d.length_mm, d.width_mm, d.height_mm, d.volume_l, m.timings_ms, ms
        )
    reason = m.reason if m.reason is not ReasonCode.NONE else ReasonCode.PIPELINE_ERROR
    return MeasureOutcome(status, reason, m.message, timings_ms=m.timings_ms, worker_ms=ms)


class MeasureWorker:
    """One measurement at a time in a worker process or thread."""

    def __init__(self, cfg: StationConfig, kind: Literal["process", "thread"] = "process") -> None:
        self.cfg = cfg
        self.kind = kind
        self._pool: concurrent.futures.Executor | None = None

    def __repr__(self) -> str:
        return f"<MeasureWorker {self.kind} {'running' if self._pool else 'stopped'}>"

    async def start(self) -> None:
        if self.kind == "process":
            # spawn, not fork: the parent runs an event loop and library threads a fork would copy.
            ctx = multiprocessing.get_context("spawn")
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=1, mp_context=ctx, initializer=_init_worker, initargs=(self.cfg,)
            )
        else:
            _init_worker(self.cfg)
            self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="measure")
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._pool, _warm)

    async def measure(self, capture: Capture, timeout_s: float) -> MeasureOutcome:
        if self._pool is None:
            raise MeasureError("the measurement worker is not running")
        loop = asyncio.get_running_loop()
        try:
            return await asyncio.wait_for(
                loop.run_in_executor(self._pool, measure_in_worker, capture), timeout_s
            )
        except TimeoutError:
            raise MeasureError(f"measurement took longer than {timeout_s:g} s") from None
        except concurrent.futures.BrokenExecutor as exc:
            # A crashed worker is replaced so the next bag is measured again.
            await self.aclose()
            await self.start()
            raise MeasureError(f"the measurement worker died ({exc})") from exc

    async def aclose(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            await asyncio.get_running_loop().run_in_executor(
                None, lambda: pool.shutdown(wait=True, cancel_futures=True)
            )
