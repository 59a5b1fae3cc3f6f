"""Run one fieldbus endpoint in a process of its own (the OPC UA server, by default).

On a thread of its own the OPC UA server still shared the interpreter lock with the loop that answers
the PLC: a storm of SCADA logins (asyncua's Python and `cryptography`'s RSA, ~7 ms a login) held
the Modbus answers back past 10 ms inside a busy machine's full test run (issue 18).  In a process
of its own it has its own interpreter, it runs below the station's priority (`opcua.process_nice`),
and a crash or a hang in it cannot take the PLC's handshake down with it.

`ProcessEndpoint` is a `FieldbusEndpoint`: the hub awaits each call as before; the call is sent to
the child (`edge.fieldbus.process_child`, which builds the endpoint there) and its reply awaited.
Events the endpoint reports (SCADA's commands and triggers) come back on the same pipe.

When the child dies or stops answering after a good start, the station goes on without it: the
endpoint logs it once, keeps the newest status and result, starts a new child with backoff, and
shows it those two first, then the station's count of results by status (the OPC UA server's
Statistics go on from there, not from zero).  A child that will not start at all fails the station's
start, naming why.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
from collections import Counter
from collections.abc import Callable
from typing import Any

from edge.fieldbus.base import EventSink, FieldbusError, Result, StationStatus
from edge.fieldbus.process_child import (
    EXIT_BAD_FRAME,
    Call,
    Event,
    FrameError,
    Init,
    Reply,
    encode,
    read_frame,
)
from edge.log import get_logger, logging_settings
from edge.results import ResultStatus

log = get_logger("fieldbus.process")

#: How long the child may take to start its endpoint (a first OPC UA start makes an RSA key and
#: writes its address-space shelf: seconds here, tens of seconds on a Pi).
START_TIMEOUT_S = 300.0
#: How long a call may take before the child is taken as hung, and replaced.
CALL_TIMEOUT_S = 30.0
#: How long closing waits for the child to exit before it is killed.
EXIT_TIMEOUT_S = 10.0
#: The first wait before a new child after one died, doubling up to the last.
RESTART_BACKOFF_S = (1.0, 30.0)


class _ChildGone(FieldbusError):
    """The child ended, or did not answer in time (and was killed), before it replied."""


class _Child:
    """One child process and the pipe to it."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc
        self.pending: dict[int, asyncio.Future[Reply]] = {}
        self.reader: asyncio.Task[None] | None = None
        self.number = 0

    @property
    def pid(self) -> int:
        return self.proc.pid

    def send(self, message: object) -> None:
        stdin = self.proc.stdin
        if stdin is None or stdin.is_closing():
            raise BrokenPipeError("the child's stdin is closed")
        stdin.write(encode(message))

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.proc.kill()


def describe_exit(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        return f"killed by signal {-code}"
    if code == EXIT_BAD_FRAME:
        return "exit code 4 (it read a bad frame)"
    return f"exit code {code}"


class ProcessEndpoint:
    """The endpoint ``builder(**kwargs)`` (``"module:callable"``, picklable arguments) served by a child.

    ``hold`` is entered around each call, as `ThreadedEndpoint`'s (virtual time on the simulated
    station); ``nice`` is added to the child's priority.  `info` is what the child's endpoint last
    said of itself (`child_info()`: the OPC UA server's URL and session count)."""

    def __init__(
        self,
        builder: str,
        kwargs: dict[str, Any],
        *,
        name: str,
        hold: Callable[[], contextlib.AbstractContextManager[None]] = contextlib.nullcontext,
        nice: int = 0,
        start_timeout_s: float = START_TIMEOUT_S,
        call_timeout_s: float = CALL_TIMEOUT_S,
        restart_backoff_s: tuple[float, float] = RESTART_BACKOFF_S,
    ) -> None:
        self.builder, self.kwargs, self.name = builder, kwargs, name
        self._hold, self._nice = hold, nice
        self._start_timeout_s, self._call_timeout_s = start_timeout_s, call_timeout_s
        self._backoff_s = restart_backoff_s
        self.info: dict[str, Any] = {}
        self.restarts = 0
        self._child: _Child | None = None
        self._sink: EventSink | None = None
        self._closing = False
        self._restarting: asyncio.Task[None] | None = None
        self._last_status: StationStatus | None = None
        self._last_result: Result | None = None
        # Every result shown, by status: a replaced child is told them (`restore_counts`), so that
        # the counters it serves go on from the station's figures rather than from zero.
        self._counts: Counter[ResultStatus] = Counter()

    def __repr__(self) -> str:
        where = f" in process {self._child.pid}" if self._child is not None else " (no process)"
        return f"<ProcessEndpoint {self.name} {self.builder}{where}>"

    @property
    def pid(self) -> int | None:
        return self._child.pid if self._child is not None else None

    @property
    def endpoint_url(self) -> str | None:
        url = self.info.get("endpoint_url")
        return str(url) if url is not None else None

    def session_count(self) -> int:
        return int(self.info.get("sessions", 0))

    def process_status(self) -> dict[str, Any]:
        """For `edge status`: the child's process id (None between children) and its restarts."""
        return {"pid": self.pid, "restarts": self.restarts, **self.info}

    async def start(self, sink: EventSink) -> None:
        if self._sink is not None:
            raise FieldbusError(f"{self.name}: already started")
        self._sink, self._closing = sink, False
        try:
            self._child = await self._spawn()
        except BaseException:
            self._sink = None
            raise

    async def show_result(self, result: Result) -> None:
        self._last_result = result
        self._counts[result.status] += 1  # before the call: a child replaced meanwhile is told it
        await self._call("show_result", result)

    async def show_status(self, status: StationStatus) -> None:
        self._last_status = status
        await self._call("show_status", status)

    async def aclose(self) -> None:
        if self._sink is None:
            return
        self._closing = True
        restarting, self._restarting = self._restarting, None
        if restarting is not None:
            restarting.cancel()
            await asyncio.gather(restarting, return_exceptions=True)
        child, self._child = self._child, None
        self._sink = None
        if child is not None:
            await self._close_child(child)

    # --- the child ---------------------------------------------------------------------------------

    async def _spawn(self) -> _Child:
        """A new child, its endpoint started; raises `FieldbusError` (naming why) and leaves none."""
        try:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "edge.fieldbus.process_child", str(os.getpid()),
                stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
                start_new_session=True,  # a terminal Ctrl-C is the station's to handle
            )  # fmt: skip
        except OSError as exc:
            raise FieldbusError(f"{self.name}: could not start its process: {exc}") from None
        child = _Child(proc)
        child.reader = asyncio.ensure_future(self._read(child))
        child.reader.set_name(f"{self.name} process reader")
        init = Init(self.builder, self.kwargs, self.name, list(sys.path), logging_settings(), self._nice)
        try:
            child.send(init)
            await self._ask(child, "start", (), self._start_timeout_s)
        except BaseException:
            await self._reap(child)
            raise
        log.info("fieldbus_process_started", endpoint=self.name, pid=child.pid)
        return child

    async def _call(self, method: str, *args: Any) -> None:
        """A show call: one the child cannot take because it ended (or hung, and was killed) is no
        error here, as one between children is not: the next child is shown the newest status and
        result first.  An error the endpoint itself reports is raised."""
        child = self._child
        if self._sink is None:
            raise FieldbusError(f"{self.name}: not started")
        if child is None:
            return
        try:
            await self._ask(child, method, args, self._call_timeout_s)
        except _ChildGone as exc:
            log.debug("fieldbus_process_call_kept", endpoint=self.name, call=method, why=str(exc))

    async def _ask(self, child: _Child, method: str, args: tuple[Any, ...], timeout_s: float) -> None:
        child.number += 1
        number = child.number
        future: asyncio.Future[Reply] = asyncio.get_running_loop().create_future()
        child.pending[number] = future
        try:
            child.send(Call(number, method, args))
            # `asyncio.timeout`, not `wait_for`: Python 3.11's wait_for returns the result when the
            # reply and a cancellation arrive together, and the cancellation is lost (the station's
            # status task then ran on after its shutdown had cancelled it, and the station hung).
            with self._hold():
                async with asyncio.timeout(timeout_s):
                    reply = await future
        except TimeoutError:
            log.error(
                "fieldbus_process_hung", endpoint=self.name, pid=child.pid, call=method, waited_s=timeout_s
            )
            child.kill()  # the reader sees it end, and a new one is started
            raise _ChildGone(
                f"{self.name}: its process did not answer {method} within {timeout_s:g} s"
            ) from None
        except (BrokenPipeError, ConnectionResetError):
            raise _ChildGone(f"{self.name}: its process has ended") from None
        finally:
            child.pending.pop(number, None)
        if reply.error is not None:
            raise FieldbusError(
                reply.error if reply.error.startswith(self.name) else f"{self.name}: {reply.error}"
            )

    async def _read(self, child: _Child) -> None:
        """Replies and events from ``child`` until its stdout ends; then it is reaped, and replaced."""
        stdout = child.proc.stdout
        assert stdout is not None
        why = ""
        try:
            while (message := await read_frame(stdout)) is not None:
                if isinstance(message, Reply):
                    if message.info and self._child in (child, None):
                        self.info = message.info  # with each reply, and whenever it changes
                    future = child.pending.get(message.number)
                    if future is not None and not future.done():
                        future.set_result(message)
                elif isinstance(message, Event) and self._sink is not None and self._child in (child, None):
                    self._sink(message.event)
        except FrameError as exc:
            why = str(exc)
            child.kill()
        code = await child.proc.wait()
        ended = _ChildGone(f"{self.name}: its process ended ({describe_exit(code)})")
        for future in child.pending.values():
            if not future.done():
                future.set_exception(ended)
        if self._child is child and not self._closing:
            self._child = None
            self.info = {**self.info, "sessions": 0}  # its clients went with it
            log.error("fieldbus_process_ended", endpoint=self.name, pid=child.pid, exit=describe_exit(code),
                      frame_error=why or None)  # fmt: skip
            self._restarting = asyncio.ensure_future(self._restart())
            self._restarting.set_name(f"{self.name} process restart")

    async def _restart(self) -> None:
        """A new child after one ended, with backoff; shown the newest status and result first."""
        wait_s, longest_s = self._backoff_s
        while not self._closing:
            await asyncio.sleep(wait_s)
            try:
                child = await self._spawn()
            except FieldbusError as exc:
                wait_s = min(wait_s * 2, longest_s)
                log.error(
                    "fieldbus_process_restart_failed", endpoint=self.name, error=str(exc), retry_in_s=wait_s
                )
                continue
            if self._closing:
                await self._close_child(child)
                return
            self._child = child  # from here on, its end is its reader's to handle
            self.restarts += 1
            log.warning(
                "fieldbus_process_restarted", endpoint=self.name, pid=child.pid, restarts=self.restarts
            )
            # Read at the time of sending: a newer one the hub sends meanwhile goes after it, or is it.
            # The counts go last, read as they are sent: they overwrite what the replayed result
            # added, and a result shown meanwhile is either in them or reaches the child after them.
            replay = (
                ("show_status", "_last_status"),
                ("show_result", "_last_result"),
                ("restore_counts", "_counts"),
            )
            for method, last in replay:
                value = getattr(self, last)
                if value is None or (method == "restore_counts" and not value):
                    continue
                if method == "restore_counts":
                    value = dict(value)
                try:
                    await self._ask(child, method, (value,), self._call_timeout_s)
                except FieldbusError as exc:
                    log.warning("fieldbus_process_not_shown", endpoint=self.name, call=method, error=str(exc))
                    return
            return

    async def _close_child(self, child: _Child) -> None:
        """Close the child's endpoint and let it exit; one that has died or hangs is killed, and said."""
        try:
            await self._ask(child, "aclose", (), min(self._call_timeout_s, EXIT_TIMEOUT_S))
        except _ChildGone as exc:
            log.warning("fieldbus_process_close_failed", endpoint=self.name, error=str(exc))
        finally:
            await self._reap(child)

    async def _reap(self, child: _Child) -> None:
        """Close the child's stdin (it exits at once if still there), wait for it, kill it if need be."""
        stdin = child.proc.stdin
        if stdin is not None and not stdin.is_closing():
            stdin.close()
        try:
            async with asyncio.timeout(EXIT_TIMEOUT_S):
                await asyncio.shield(child.proc.wait())
        except TimeoutError:
            log.error("fieldbus_process_killed", endpoint=self.name, pid=child.pid, waited_s=EXIT_TIMEOUT_S)
            child.kill()
            await child.proc.wait()
        if child.reader is not None and child.reader is not asyncio.current_task():
            await asyncio.gather(child.reader, return_exceptions=True)
