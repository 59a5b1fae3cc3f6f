"""Run a reader that drives a native SDK in a child process, so that the SDK's crash is an error.

librealsense's non-real-time playback is known to crash or hang when its pipeline is stopped with a
frame still being queued (librealsense #3126, #8625), and a malformed file can bring a native decoder
down with it.  In the reading process that is a segfault: the importer and whatever called it die
with no message.  In a child it is an exit by signal, which becomes a `RecordingError` naming the
file, after one more try in a fresh child (the crash depends on thread timing, not on the file).
"""

from __future__ import annotations

import multiprocessing
import signal
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, TypeVar

import structlog

from edge.log import logging_settings
from edge.vision.recordings.base import RecordingError

log = structlog.get_logger(component="vision.recordings")

T = TypeVar("T")

ATTEMPTS = 2  # a crash or hang is tried once more in a fresh child
STOP_GRACE_S = 5.0  # how long a child that has answered may take to exit before it is killed


def _child(
    conn: Connection, fn: Callable[..., Any], args: tuple[Any, ...], log_settings: dict[str, Any]
) -> None:
    import os
    import sys

    from edge.log import configure_logging

    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # the SDK's prints never reach a --json output
    configure_logging(**log_settings) if log_settings else configure_logging("warning", "json")
    try:
        result = ("ok", fn(*args))
    except RecordingError as exc:
        result = ("error", str(exc))
    except Exception as exc:  # a reader's bug still reaches the parent as a message, not a lost child
        result = ("error", f"{type(exc).__name__}: {exc}")
    conn.send(result)
    conn.close()


def _exit_reason(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return f"it crashed ({signal.Signals(-code).name})"
        except ValueError:
            return f"it crashed (signal {-code})"
    return f"it exited with status {code} without answering"


def run_isolated(fn: Callable[..., T], args: tuple[Any, ...], path: Path, sdk: str, timeout_s: float) -> T:
    """``fn(*args)`` in a spawned child; its `RecordingError` is re-raised as it is.

    A child that crashes, exits without an answer or takes longer than ``timeout_s`` is tried once
    more; the second time it is a `RecordingError` "``path``: the ``sdk`` could not read it: it
    crashed (SIGSEGV) (tried 2 times)", or the like.  The child logs as this process does.
    ``fn`` and ``args`` must pickle (a module-level function)."""
    ctx = multiprocessing.get_context("spawn")
    reason = ""
    for attempt in range(1, ATTEMPTS + 1):
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_child, args=(child, fn, args, logging_settings()), daemon=True)
        proc.start()
        child.close()
        try:
            answer = parent.recv() if parent.poll(timeout_s) else None
        except EOFError:  # the child died before answering
            answer = None
        finally:
            parent.close()
        proc.join(STOP_GRACE_S if answer is not None else 0.5)
        timed_out = False
        if proc.is_alive():
            timed_out = answer is None
            proc.kill()
            proc.join()
            if answer is not None:
                log.warning("reader did not exit after answering; killed", file=str(path), sdk=sdk)
        if answer is not None:
            kind, value = answer
            if kind == "error":
                raise RecordingError(value)
            return value
        reason = f"it did not answer within {timeout_s:g} s" if timed_out else _exit_reason(proc.exitcode)
        log.warning("reader failed", file=str(path), sdk=sdk, attempt=attempt, reason=reason)
    raise RecordingError(f"{path}: the {sdk} could not read it: {reason} (tried {ATTEMPTS} times)")
