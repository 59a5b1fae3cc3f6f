"""An endpoint on a loop of its own: its work runs on its thread, its events reach the hub's loop,
and blocking work there does not hold the hub's loop."""

from __future__ import annotations

import asyncio
import contextlib
import sys
import threading
import time

import pytest

from edge.clock import VirtualClock, hold_time
from edge.fieldbus.base import (
    BagArrived,
    EventSink,
    FieldbusError,
    FieldbusEvent,
    FieldbusHub,
    Result,
    StationStatus,
)
from edge.fieldbus.threaded import SWITCH_INTERVAL_S, ThreadedEndpoint, unwrap
from edge.packml import State
from tests.fieldbus.helpers import result

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]


class Recording:
    """An endpoint that notes the thread of each call; ``block_s`` blocks its own loop in a call."""

    name = "recording"

    def __init__(self, *, fail_start: bool = False, block_s: float = 0.0) -> None:
        self.calls: list[tuple[str, str]] = []
        self.fail_start = fail_start
        self.block_s = block_s
        self.sink: EventSink | None = None

    def _note(self, call: str) -> None:
        self.calls.append((call, threading.current_thread().name))

    async def start(self, sink: EventSink) -> None:
        self._note("start")
        if self.fail_start:
            raise FieldbusError("recording cannot start: port 4840 is taken")
        self.sink = sink

    async def show_result(self, result: Result) -> None:
        self._note("show_result")
        assert self.sink is not None
        self.sink(BagArrived(f"after-{result.sequence}"))

    async def show_status(self, status: StationStatus) -> None:
        self._note("show_status")
        time.sleep(self.block_s)  # asyncua's Python holding its own loop

    async def aclose(self) -> None:
        self._note("aclose")


async def test_calls_run_on_the_endpoints_thread_and_events_reach_the_hubs_loop() -> None:
    inner = Recording()
    ep = ThreadedEndpoint(inner)
    hub = FieldbusHub([ep])
    assert unwrap(ep) is inner and unwrap(inner) is inner and ep.name == "recording"
    async with hub:
        assert "on thread recording-loop" in repr(ep)
        await hub.publish_result(result(7))
        await hub.set_status(StationStatus(state=State.IDLE, ready=True))
        events: list[FieldbusEvent] = []
        async for event in hub.events():
            events.append(event)
            break
    assert events == [BagArrived("after-7")]  # put on the hub's queue from its own loop's thread
    assert [c for c, _ in inner.calls] == ["start", "show_result", "show_status", "aclose"]
    assert {t for _, t in inner.calls} == {"recording-loop"}
    assert not [t for t in threading.enumerate() if t.name == "recording-loop"], "the thread ended"
    assert sys.getswitchinterval() <= SWITCH_INTERVAL_S


async def test_the_hubs_loop_runs_on_while_the_endpoint_blocks_its_own() -> None:
    ep = ThreadedEndpoint(Recording(block_s=0.3))
    await ep.start(lambda e: None)
    ticks = 0

    async def tick() -> None:
        nonlocal ticks
        while True:
            await asyncio.sleep(0.01)
            ticks += 1

    ticker = asyncio.create_task(tick())
    try:
        t0 = time.perf_counter()
        await ep.show_status(StationStatus(state=State.IDLE, ready=True))
        assert time.perf_counter() - t0 >= 0.3
        assert ticks >= 10, f"the hub's loop ran {ticks} times in 0.3 s"
    finally:
        ticker.cancel()
        await ep.aclose()


async def test_a_start_that_fails_raises_its_error_and_leaves_no_thread() -> None:
    ep = ThreadedEndpoint(Recording(fail_start=True))
    with pytest.raises(FieldbusError, match="recording cannot start: port 4840 is taken"):
        await ep.start(lambda e: None)
    assert not [t for t in threading.enumerate() if t.name == "recording-loop"]
    await ep.aclose()  # nothing to close: harmless


async def test_calls_before_start_or_after_close_are_named_errors() -> None:
    ep = ThreadedEndpoint(Recording())
    with pytest.raises(FieldbusError, match=r"^recording: not started$"):
        await ep.show_result(result(1))
    await ep.start(lambda e: None)
    with pytest.raises(FieldbusError, match=r"^recording: already started$"):
        await ep.start(lambda e: None)
    await ep.aclose()
    await ep.aclose()  # closing twice is harmless
    with pytest.raises(FieldbusError, match=r"^recording: not started$"):
        await ep.show_status(StationStatus(state=State.IDLE, ready=True))


@pytest.mark.parametrize("held", [True, False])
async def test_virtual_time_stands_still_while_the_endpoint_works_when_held(held: bool) -> None:
    """The simulated station's clock jumps whenever its loop's tasks all wait: a call on the other
    thread is real work, as a socket round trip is, so the station holds the clock through it."""
    clock = VirtualClock(time_scale=0.0)
    hold = (lambda: hold_time(clock)) if held else contextlib.nullcontext
    ep = ThreadedEndpoint(Recording(block_s=0.2), hold=hold)
    await ep.start(lambda e: None)
    sleeper = asyncio.create_task(clock.sleep(100.0))  # e.g. a cycle's timeout
    try:
        await asyncio.sleep(0)
        await ep.show_status(StationStatus(state=State.IDLE, ready=True))
        assert (clock.now(), sleeper.done()) == ((0.0, False) if held else (100.0, True))
    finally:
        sleeper.cancel()
        await ep.aclose()


async def test_a_call_after_its_loop_stopped_under_it_is_a_named_error() -> None:
    ep = ThreadedEndpoint(Recording())
    await ep.start(lambda e: None)
    loop, thread = ep._loop, ep._thread
    assert loop is not None and thread is not None
    loop.call_soon_threadsafe(loop.stop)  # as if the loop had ended by itself
    thread.join(5)
    with pytest.raises(FieldbusError, match=r"^recording: its event loop has stopped$"):
        await ep.show_status(StationStatus(state=State.IDLE, ready=True))
    with pytest.raises(FieldbusError, match=r"^recording: its event loop has stopped$"):
        await ep.aclose()  # the inner close cannot run there: said, and the wrapper is released
    await ep.aclose()
    assert ep._loop is None and ep._thread is None
