"""An endpoint for `edge.fieldbus.process.ProcessEndpoint`'s tests, built in the child process.

It writes each call it gets, with its process id, as a JSON line to ``record`` (the test reads the
file back), answers each result with a `BagArrived` event, and can be told to misbehave: refuse to
start, hang, print to stdout, or die on a given call."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from edge.fieldbus.base import BagArrived, EventSink, FieldbusError, Result, StationStatus
from edge.log import get_logger

log = get_logger("tests.process_helpers")


class Recording:
    name = "recording"

    def __init__(
        self,
        record: str,
        *,
        fail_start: bool = False,
        die_on: str = "",
        hang_on: str = "",
        chatty: bool = False,
        bug_on: str = "",
        slow_s: float = 0.0,
    ) -> None:
        self.record = Path(record)
        self.fail_start, self.die_on, self.hang_on, self.chatty, self.bug_on = (
            fail_start, die_on, hang_on, chatty, bug_on,
        )  # fmt: skip
        self.slow_s = slow_s  # each status takes this long (blocking its loop, as asyncua's Python does)
        self.sink: EventSink | None = None
        self.shown: list[Any] = []

    def _note(self, call: str, **extra: Any) -> None:
        with self.record.open("a", encoding="utf-8") as fh:
            fh.write(json.dumps({"call": call, "pid": os.getpid(), "nice": os.nice(0), **extra}) + "\n")
        if self.chatty:
            print(f"a stray print during {call}")  # must not reach the frames on stdout
        if call == self.die_on:
            os._exit(9)
        if call == self.hang_on:
            time.sleep(3600)
        if call == self.bug_on:
            raise KeyError(call)

    def child_info(self) -> dict[str, Any]:
        return {"endpoint_url": f"rec://{os.getpid()}", "sessions": len(self.shown)}

    async def start(self, sink: EventSink) -> None:
        if self.fail_start:
            raise FieldbusError("recording cannot start: port 4840 is taken")
        self.sink = sink
        log.info("recording_started", pid=os.getpid())
        self._note("start")

    async def show_result(self, result: Result) -> None:
        self.shown.append(result.sequence)
        self._note("show_result", sequence=result.sequence)
        assert self.sink is not None
        self.sink(BagArrived(f"after-{result.sequence}"))

    async def restore_counts(self, by_status: dict[Any, int]) -> None:
        self._note("restore_counts", counts={str(k): n for k, n in sorted(by_status.items())})

    async def show_status(self, status: StationStatus) -> None:
        self._note("show_status", state=status.state.name)
        time.sleep(self.slow_s)

    async def aclose(self) -> None:
        self._note("aclose")


class Uncounting:
    """A `Recording` without the optional `restore_counts` (an endpoint that counts nothing)."""

    name = "recording"

    def __init__(self, record: str, **kwargs: Any) -> None:
        self._inner = Recording(record, **kwargs)
        self.start, self.show_result, self.show_status, self.aclose = (
            self._inner.start, self._inner.show_result, self._inner.show_status, self._inner.aclose,
        )  # fmt: skip

    def child_info(self) -> dict[str, Any]:
        return self._inner.child_info()


def calls(record: Path) -> list[dict[str, Any]]:
    """What the child's endpoint was called with, in order (none if it never wrote)."""
    if not record.exists():
        return []
    return [json.loads(line) for line in record.read_text(encoding="utf-8").splitlines()]
