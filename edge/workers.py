"""What every worker process the station spawns shares: it ignores SIGINT, and its parent stops it.

A Ctrl-C at a terminal reaches the whole process group.  Unignored, each worker process dies in the
middle of reading its next job and prints its own ``KeyboardInterrupt`` traceback under the
station's clean exit; ignored, the parent's shutdown (``pool.shutdown``) ends it.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


def ignore_interrupts() -> None:
    """Ignore SIGINT in this (worker) process: its parent, not the signal, stops it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def interrupts_ignored() -> Iterator[None]:
    """SIGINT ignored while worker processes are spawned, so they start ignoring it (a spawned Python
    keeps an inherited SIG_IGN) and a Ctrl-C during their start-up gives no traceback either; the
    parent's own handler (asyncio's, or the default) is put back at once.  Only the main thread can
    set a handler; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, saved)
