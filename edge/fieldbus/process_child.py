"""The child side of `edge.fieldbus.process.ProcessEndpoint`: one endpoint served in a process of
its own, ``python -m edge.fieldbus.process_child``.

The parent and the child speak in frames on the child's stdin and stdout: a 4-byte big-endian length,
then a pickle.  The first frame from the parent is `Init`; then each `Call` gets one `Reply`, in
order, and the child sends an `Event` frame whenever its endpoint reports one.  The child's own
stdout is moved to stderr first, so a stray print cannot corrupt the frames; its log lines go to
stderr, as the station's do.

When its stdin ends without a close (the station was killed), the child exits at once: nothing it
holds is worth more than the port it would keep from the station's next start.  On Linux the kernel
also kills it when the station's process ends (``PR_SET_PDEATHSIG``), should it be busy in a call.
"""

from __future__ import annotations

import asyncio
import gc
import importlib
import os
import pickle
import struct
import sys
from dataclasses import dataclass, field
from typing import Any, BinaryIO

#: Largest frame either side accepts: a result or a status is a few kB.
MAX_FRAME_BYTES = 16 * 1024 * 1024
_HEADER = struct.Struct(">I")
#: The child's exit codes the parent names (anything else is the endpoint's own failure).
EXIT_BAD_INIT = 3
EXIT_BAD_FRAME = 4
PR_SET_PDEATHSIG = 1  # prctl(2)
#: How often the child looks whether its endpoint's `child_info()` changed.
INFO_PERIOD_S = 1.0


class FrameError(Exception):
    """A frame that is not one: too long, cut short, or not a pickle of a known message."""


@dataclass(frozen=True)
class Init:
    """What to serve: ``builder`` is ``"module:callable"``, called with ``kwargs``."""

    builder: str
    kwargs: dict[str, Any]
    name: str
    sys_path: list[str] = field(default_factory=list)
    log: dict[str, Any] = field(default_factory=dict)  # `edge.log.logging_settings()` of the parent
    nice: int = 0


@dataclass(frozen=True)
class Call:
    number: int
    method: str  # one of METHODS
    args: tuple[Any, ...] = ()


@dataclass(frozen=True)
class Reply:
    number: int
    error: str | None = None  # None: done
    info: dict[str, Any] = field(default_factory=dict)  # the endpoint's `child_info()`, if it has one


@dataclass(frozen=True)
class Event:
    event: Any  # a `FieldbusEvent`


# restore_counts: an endpoint that counts results (the OPC UA server's Statistics) is told the
# station's counts after it replaced one that ended; an endpoint without it answers an error, logged.
METHODS = ("start", "show_result", "show_status", "restore_counts", "aclose")


def encode(message: object) -> bytes:
    body = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    if len(body) > MAX_FRAME_BYTES:
        raise FrameError(
            f"a {type(message).__name__} frame of {len(body)} bytes is over the {MAX_FRAME_BYTES}-byte limit"
        )
    return _HEADER.pack(len(body)) + body


async def read_frame(reader: asyncio.StreamReader) -> object | None:
    """The next message, or None at a clean end of the stream (between frames)."""
    try:
        head = await reader.readexactly(_HEADER.size)
    except asyncio.IncompleteReadError as exc:
        if not exc.partial:
            return None
        raise FrameError(f"the stream ended {len(exc.partial)} bytes into a frame header") from None
    (size,) = _HEADER.unpack(head)
    if size > MAX_FRAME_BYTES:
        raise FrameError(f"a frame of {size} bytes is over the {MAX_FRAME_BYTES}-byte limit")
    try:
        body = await reader.readexactly(size)
    except asyncio.IncompleteReadError as exc:
        raise FrameError(f"the stream ended {len(exc.partial)} of {size} bytes into a frame") from None
    try:
        message = pickle.loads(body)
    except Exception as exc:
        raise FrameError(f"a {size}-byte frame is not a message: {type(exc).__name__}: {exc}") from None
    if not isinstance(message, Init | Call | Reply | Event):
        raise FrameError(f"a frame holds a {type(message).__name__}, not a message")
    return message


def build(init: Init) -> Any:
    """The endpoint ``init`` names, built in this process."""
    module, _, attr = init.builder.partition(":")
    if not module or not attr:
        raise FrameError(f"builder {init.builder!r} is not 'module:callable'")
    return getattr(importlib.import_module(module), attr)(**init.kwargs)


class _Child:
    def __init__(self, init: Init, out: BinaryIO) -> None:
        self.init = init
        self._out = out
        self.endpoint: Any = None

    def send(self, message: object) -> None:
        self._out.write(encode(message))
        self._out.flush()

    def info(self) -> dict[str, Any]:
        get = getattr(self.endpoint, "child_info", None)
        return dict(get()) if callable(get) else {}

    async def call(self, call: Call) -> bool:
        """Run one call and reply; False once the endpoint is closed."""
        from edge.errors import EdgeError
        from edge.log import get_logger

        if call.method not in METHODS:
            self.send(Reply(call.number, f"{call.method!r} is not an endpoint call"))
            return True
        if self.endpoint is None and call.method != "start":
            self.send(Reply(call.number, f"{call.method} before start"))
            return call.method != "aclose"
        if self.endpoint is not None and not hasattr(self.endpoint, call.method):  # an optional call
            self.send(Reply(call.number, f"{self.init.name} does not take {call.method}", self.info()))
            return True
        args = (self._sink,) if call.method == "start" else call.args
        try:
            if self.endpoint is None:
                self.endpoint = build(self.init)  # here, so that a refusal (bad settings) is start's reply
            await getattr(self.endpoint, call.method)(*args)
        except EdgeError as exc:
            self.send(Reply(call.number, str(exc), self.info()))
            return call.method != "aclose"
        except Exception as exc:  # the endpoint's bug: logged here with its traceback, named there
            get_logger("fieldbus.process").exception("fieldbus_child_call_failed", call=call.method)
            self.send(Reply(call.number, f"{type(exc).__name__}: {exc}", self.info()))
            return call.method != "aclose"
        if call.method == "start":
            gc.freeze()  # its start-up heap (an OPC UA address space) is no garbage: collections skip it
        self.send(Reply(call.number, None, self.info()))
        return call.method != "aclose"

    def _sink(self, event: Any) -> None:
        self.send(Event(event))

    async def report(self, every_s: float = INFO_PERIOD_S) -> None:
        """Send the endpoint's `child_info()` whenever it changes (an unnumbered `Reply`): the OPC UA
        sessions open and close between the station's calls."""
        last: dict[str, Any] = {}
        while True:
            await asyncio.sleep(every_s)
            if self.endpoint is None:
                continue
            info = self.info()
            if info != last:
                self.send(Reply(0, None, info))
                last = info


async def serve(stdin: BinaryIO, stdout: BinaryIO) -> int:
    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader(limit=MAX_FRAME_BYTES)
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), stdin)
    init = await read_frame(reader)
    if not isinstance(init, Init):
        print(
            f"edge.fieldbus.process_child: the first frame is {type(init).__name__}, not Init",
            file=sys.stderr,
        )
        return EXIT_BAD_INIT
    if init.nice:
        os.nice(init.nice)  # before any thread starts: Linux keeps a nice value per thread
    sys.path[:] = init.sys_path or sys.path
    from edge.log import configure_logging

    configure_logging(**init.log) if init.log else configure_logging("info", "json")
    child = _Child(init, stdout)
    reporter = asyncio.ensure_future(child.report())
    try:
        while True:
            message = await read_frame(reader)
            if message is None:  # the station is gone without closing us: go at once, freeing the port
                os._exit(0)
            if not isinstance(message, Call):
                raise FrameError(f"expected a Call, got {type(message).__name__}")
            if not await child.call(message):
                return 0
    finally:
        reporter.cancel()


def die_with_parent(parent_pid: int | None) -> None:
    """On Linux, have the kernel kill this process when the station's ends, however it ends (the
    end of stdin says the same, but only once the loop next reads it)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if parent_pid is not None and os.getppid() != parent_pid:  # it had gone already
        os._exit(0)


def main() -> None:
    parent = sys.argv[1] if len(sys.argv) > 1 else ""
    die_with_parent(int(parent) if parent.isdigit() else None)
    frames_out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")  # buffered: each frame written whole
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # stray prints go to the log, not into frames
    try:
        code = asyncio.run(serve(sys.stdin.buffer, frames_out))
    except FrameError as exc:
        print(f"edge.fieldbus.process_child: {exc}", file=sys.stderr)
        code = EXIT_BAD_FRAME
    sys.exit(code)


if __name__ == "__main__":
    # Run as the module by its own name: the frames' classes must be the ones the parent pickled.
    from edge.fieldbus.process_child import main as _main

    _main()
