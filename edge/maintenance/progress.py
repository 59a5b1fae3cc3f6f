"""Progress of a long request (`edge home`, `edge capture`): the controller's status polled on a
second connection while the request runs, shown as one rewritten line on a terminal and as plain
lines (one every few seconds, and whenever the step changes) otherwise.

`progress_line` is pure; `ProgressPrinter` decides what to print and when; `with_progress` is the
thin async shell.  The request's own outcome is untouched: progress never turns a failure into a
success, and a status poll that fails only stops the progress.
"""

from __future__ import annotations

import asyncio
import contextlib
import shutil
from collections.abc import Awaitable, Callable
from typing import Any, TextIO

from edge.errors import EdgeError

POLL_S = 0.5
PLAIN_EVERY_S = 5.0


def progress_line(what: str, status: dict[str, Any], elapsed_s: float) -> str:
    """``home: homing the rail, rail at -12.3 deg (moving), 4.5 s``."""
    job = status.get("maintenance") or {}
    step = job.get("step") if isinstance(job, dict) and job.get("job") == what else None
    rig = status.get("rig") or {}
    angle = rig.get("angle_deg") if isinstance(rig, dict) else None
    at = f"rail at {angle:.1f} deg ({rig.get('state', '?')})" if isinstance(angle, int | float) else ""
    parts = [p for p in (step or "waiting for the controller", at, f"{elapsed_s:.1f} s") if p]
    return f"{what}: {', '.join(parts)}"


class ProgressPrinter:
    """Prints progress lines to ``out``: rewritten in place on a TTY, plain lines otherwise."""

    def __init__(
        self, out: TextIO, *, tty: bool, plain_every_s: float = PLAIN_EVERY_S, columns: int | None = None
    ) -> None:
        self.out, self.tty, self.plain_every_s = out, tty, plain_every_s
        # A rewritten line must not wrap, or the carriage return rewrites only its last part.
        self.columns = columns if columns is not None else shutil.get_terminal_size().columns
        self._last_step: str | None = None
        self._last_plain_s: float | None = None
        self._width = 0

    def show(self, what: str, status: dict[str, Any], elapsed_s: float) -> None:
        line = progress_line(what, status, elapsed_s)
        if self.tty:
            line = line[: max(10, self.columns - 1)]
            pad = max(0, self._width - len(line))
            self.out.write("\r" + line + " " * pad)
            self._width = len(line)
            self.out.flush()
            return
        job = status.get("maintenance") or {}
        step = str(job.get("step")) if isinstance(job, dict) else None
        due = self._last_plain_s is None or elapsed_s - self._last_plain_s >= self.plain_every_s
        if step != self._last_step or due:
            self.out.write(line + "\n")
            self.out.flush()
            self._last_step, self._last_plain_s = step, elapsed_s

    def done(self) -> None:
        """End the rewritten line so that the result prints on a line of its own."""
        if self.tty and self._width:
            self.out.write("\r" + " " * self._width + "\r")
            self.out.flush()
            self._width = 0


async def with_progress(
    what: str,
    request: Awaitable[Any],
    poll: Callable[[], Awaitable[dict[str, Any]]],
    printer: ProgressPrinter,
    *,
    now: Callable[[], float],
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    poll_s: float = POLL_S,
) -> Any:
    """Await ``request`` while showing ``poll()``'s status every ``poll_s``; its result or its error."""
    started = now()
    task = asyncio.ensure_future(request)

    async def watch() -> None:
        while not task.done():
            try:
                status = await poll()
            except EdgeError:
                return  # the progress stops; the request still reports its own outcome
            if task.done():
                return
            printer.show(what, status, now() - started)
            await sleep(poll_s)

    watcher = asyncio.ensure_future(watch())
    try:
        return await task
    finally:
        watcher.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await watcher
        printer.done()


__all__ = ["ProgressPrinter", "progress_line", "with_progress"]
