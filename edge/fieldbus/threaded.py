"""Run one fieldbus endpoint on an event loop of its own, in its own thread.

The OPC UA server's work per request is asyncua's Python (a login's CreateSession, ActivateSession
and CloseSession are ~7 ms of it), and a storm of logins on the station's loop delayed the Modbus
answers the PLC waits for (issue 18: p99 12.8 ms in a full suite against 10 ms).  On its own loop,
the server's requests queue behind each other, not behind the PLC's.  The two threads still share
the interpreter lock, so the station also shortens the interval at which a thread holding it must
let a waiting one run (`SWITCH_INTERVAL_S`).

The wrapper is a `FieldbusEndpoint` itself: the hub awaits each call as before, while the call runs
on the endpoint's loop; events the endpoint reports are handed to the hub's loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
import threading
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from edge.fieldbus.base import (
    EventSink,
    FieldbusEndpoint,
    FieldbusError,
    FieldbusEvent,
    Result,
    StationStatus,
)
from edge.log import get_logger

log = get_logger("fieldbus.threaded")

T = TypeVar("T")

#: How long a thread holding the interpreter lock runs on while another waits for it (Python's
#: default is 5 ms, each time a loop thread comes back from a socket call).
SWITCH_INTERVAL_S = 0.0005
#: How long closing waits for the endpoint's thread to end.
JOIN_TIMEOUT_S = 10.0


def unwrap(endpoint: Any) -> Any:
    """The endpoint itself, whether or not it runs on a thread of its own."""
    return endpoint.inner if isinstance(endpoint, ThreadedEndpoint) else endpoint


class ThreadedEndpoint:
    """``inner``'s calls (`start`, `show_result`, `show_status`, `aclose`) run on its own loop.

    ``hold`` is entered around each call: on the simulated station, `edge.clock.hold_time` keeps
    virtual time still while the other thread works (time jumps whenever this loop's tasks all
    wait, and a wait on another thread would otherwise look like an idle station).
    """

    def __init__(
        self,
        inner: FieldbusEndpoint,
        *,
        hold: Callable[[], contextlib.AbstractContextManager[None]] = contextlib.nullcontext,
    ) -> None:
        self.inner = inner
        self.name = inner.name
        self._hold = hold
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    def __repr__(self) -> str:
        where = f" on thread {self._thread.name}" if self._thread is not None else ""
        return f"{self.inner!r}{where}"

    async def start(self, sink: EventSink) -> None:
        if self._thread is not None:
            raise FieldbusError(f"{self.name}: already started")
        hub = asyncio.get_running_loop()

        def relay(event: FieldbusEvent) -> None:
            try:
                hub.call_soon_threadsafe(sink, event)
            except RuntimeError:  # the hub's loop has closed: the station is going away
                log.warning("fieldbus_event_after_close", endpoint=self.name, event_type=type(event).__name__)

        loop = self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._serve, args=(loop,), name=f"{self.name}-loop", daemon=True
        )
        if sys.getswitchinterval() > SWITCH_INTERVAL_S:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._thread.start()
        try:
            await self._call(self.inner.start(relay))
        except BaseException:
            await self._stop_thread()
            raise

    async def show_result(self, result: Result) -> None:
        await self._call(self.inner.show_result(result))

    async def show_status(self, status: StationStatus) -> None:
        await self._call(self.inner.show_status(status))

    async def aclose(self) -> None:
        if self._thread is None:
            return
        try:
            await self._call(self.inner.aclose())
        finally:
            await self._stop_thread()

    async def _call(self, coro: Coroutine[Any, Any, T]) -> T:
        loop = self._loop
        if loop is None:
            coro.close()
            raise FieldbusError(f"{self.name}: not started")
        try:
            future = asyncio.run_coroutine_threadsafe(coro, loop)
        except RuntimeError:  # its loop has closed under it
            coro.close()
            raise FieldbusError(f"{self.name}: its event loop has stopped") from None
        with self._hold():
            return await asyncio.wrap_future(future)

    @staticmethod
    def _serve(loop: asyncio.AbstractEventLoop) -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_forever()
        finally:
            try:
                tasks = asyncio.all_tasks(loop)
                for task in tasks:
                    task.cancel()
                loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
                loop.run_until_complete(loop.shutdown_asyncgens())
                loop.run_until_complete(loop.shutdown_default_executor())
            finally:
                loop.close()

    async def _stop_thread(self) -> None:
        loop, thread = self._loop, self._thread
        self._loop = self._thread = None
        if loop is None or thread is None:
            return
        with contextlib.suppress(RuntimeError):  # it may have stopped and closed by itself meanwhile
            loop.call_soon_threadsafe(loop.stop)
        await asyncio.to_thread(thread.join, JOIN_TIMEOUT_S)
        if thread.is_alive():
            log.error("fieldbus_thread_did_not_end", endpoint=self.name, waited_s=JOIN_TIMEOUT_S)
