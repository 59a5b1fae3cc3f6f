"""Where the station's image files are drawn and encoded: a plain function call, or the measurement
worker's process (`edge.controller.measure.MeasureWorker.offload`), which maps OpenCV anyway.

The station's shell writes a picture of every bag and keeps some captures (PNG files, drawn and
encoded with OpenCV).  Done in the shell, it maps OpenCV and the OpenBLAS OpenCV brings (~30 MB
resident, issue 16's memory); handed to the worker, the shell never imports it.  The keeping rules
(free-space floors, rotation, pruning) stay in the shell: only the drawing and encoding move.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, TypeVar

T = TypeVar("T")


class Offload(Protocol):
    """Runs ``fn(*args)`` somewhere and returns its result, raising its error (called from a thread)."""

    def __call__(self, fn: Callable[..., T], *args: Any) -> T: ...


def run_here(fn: Callable[..., T], *args: Any) -> T:
    """`Offload` in the calling thread: tests, tools, and a station with no worker process."""
    return fn(*args)
