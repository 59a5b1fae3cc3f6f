"""An endpoint in a process of its own: its calls run there, its events reach the hub, and a child
that dies, hangs or reads garbage is named and replaced without the station noticing more."""

from __future__ import annotations

import asyncio
import contextlib
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from edge.clock import VirtualClock, hold_time
from edge.fieldbus.base import BagArrived, FieldbusError, FieldbusEvent, FieldbusHub, StationStatus
from edge.fieldbus.process import ProcessEndpoint
from edge.fieldbus.process_child import (
    EXIT_BAD_FRAME,
    MAX_FRAME_BYTES,
    Call,
    FrameError,
    Init,
    encode,
    read_frame,
)
from edge.log import configure_logging
from edge.packml import State
from tests.fieldbus.helpers import result
from tests.fieldbus.process_helpers import calls

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(60)]

BUILDER = "tests.fieldbus.process_helpers:Recording"
IDLE = StationStatus(state=State.IDLE, ready=True)


def endpoint(tmp_path: Path, **kwargs: Any) -> ProcessEndpoint:
    options: dict[str, Any] = {"restart_backoff_s": (0.05, 0.2)}
    options.update({k: kwargs.pop(k) for k in ("nice", "hold", "call_timeout_s") if k in kwargs})
    return ProcessEndpoint(BUILDER, {"record": str(tmp_path / "calls.jsonl"), **kwargs}, name="recording",
                           **options)  # fmt: skip


async def _until(check: Any, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.02)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with contextlib.suppress(ChildProcessError):
        return os.waitpid(pid, os.WNOHANG) == (0, 0)
    return True


async def test_calls_run_in_the_child_and_its_events_reach_the_hub(tmp_path: Path) -> None:
    ep = endpoint(tmp_path)
    hub = FieldbusHub([ep])
    async with hub:
        pid = ep.pid
        assert pid is not None and pid != os.getpid() and f"in process {pid}" in repr(ep)
        await hub.publish_result(result(7))
        await hub.set_status(IDLE)
        events: list[FieldbusEvent] = []
        async for event in hub.events():
            events.append(event)
            break
        assert ep.endpoint_url == f"rec://{pid}" and ep.session_count() == 1  # the child's own account
    assert events == [BagArrived("after-7")]
    seen = calls(tmp_path / "calls.jsonl")
    assert [c["call"] for c in seen] == ["start", "show_result", "show_status", "aclose"]
    assert {c["pid"] for c in seen} == {pid}
    await _until(lambda: not _alive(pid))
    await ep.aclose()  # closing twice is harmless


async def test_the_child_runs_below_the_stations_priority(tmp_path: Path) -> None:
    ep = endpoint(tmp_path, nice=5)
    await ep.start(lambda e: None)
    await ep.aclose()
    assert [c["nice"] for c in calls(tmp_path / "calls.jsonl")] == [os.nice(0) + 5] * 2


async def test_a_start_refused_in_the_child_is_its_error_here_and_leaves_no_process(tmp_path: Path) -> None:
    ep = endpoint(tmp_path, fail_start=True)
    with pytest.raises(FieldbusError, match=r"^recording cannot start: port 4840 is taken$"):
        await ep.start(lambda e: None)
    assert ep.pid is None
    await ep.aclose()  # nothing to close
    bad = ProcessEndpoint("tests.fieldbus.no_such_module:Recording", {}, name="recording")
    with pytest.raises(
        FieldbusError, match=r"^recording: ModuleNotFoundError: No module named 'tests.fieldbus.no"
    ):
        await bad.start(lambda e: None)


async def test_calls_before_start_are_named_errors_and_an_endpoint_bug_is_named(tmp_path: Path) -> None:
    ep = endpoint(tmp_path, bug_on="show_status")
    with pytest.raises(FieldbusError, match=r"^recording: not started$"):
        await ep.show_result(result(1))
    await ep.start(lambda e: None)
    try:
        with pytest.raises(FieldbusError, match=r"^recording: already started$"):
            await ep.start(lambda e: None)
        with pytest.raises(FieldbusError, match=r"^recording: KeyError: 'show_status'$"):
            await ep.show_status(IDLE)
        await ep.show_result(result(2))  # the child lives on after its endpoint's failure
    finally:
        await ep.aclose()


async def test_a_child_that_dies_is_named_replaced_and_shown_the_newest_status_and_result(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    configure_logging("info", "json")
    ep = endpoint(tmp_path)
    events: list[FieldbusEvent] = []
    await ep.start(events.append)
    try:
        await ep.show_status(IDLE)
        await ep.show_result(result(2))
        await ep.show_result(result(3))
        first = ep.pid
        assert first is not None
        os.kill(first, signal.SIGKILL)  # a crash, or the OOM killer
        await _until(lambda: ep.pid is None)  # between children
        await ep.show_status(StationStatus(state=State.EXECUTE))  # no error: kept for the next child
        await _until(lambda: ep.restarts == 1 and len(calls(tmp_path / "calls.jsonl")) >= 8)
        second = ep.pid
        assert second not in (None, first)
        after = [c for c in calls(tmp_path / "calls.jsonl") if c["pid"] == second]
        assert [(c["call"], c.get("state"), c.get("sequence"), c.get("counts")) for c in after] == [
            ("start", None, None, None),
            ("show_status", "EXECUTE", None, None),
            ("show_result", None, 3, None),
            ("restore_counts", None, None, {"ok": 2}),  # the station's count, over what the replay added
        ]
        await _until(lambda: len(events) == 3)
        assert events == [BagArrived("after-2")] + [BagArrived("after-3")] * 2  # shown again: its event again
    finally:
        await ep.aclose()
    err = capfd.readouterr().err
    assert '"event": "fieldbus_process_ended"' in err and "killed by signal 9" in err
    assert '"event": "fieldbus_process_restarted"' in err
    assert '"event": "recording_started"' in err, "the child logs in the station's format, on its stderr"


async def test_an_endpoint_without_counts_is_replaced_and_shown_the_rest_with_a_warning(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    configure_logging("info", "json")
    ep = ProcessEndpoint(
        "tests.fieldbus.process_helpers:Uncounting", {"record": str(tmp_path / "calls.jsonl")},
        name="recording", restart_backoff_s=(0.05, 0.2),
    )  # fmt: skip
    await ep.start(lambda e: None)
    try:
        await ep.show_status(IDLE)
        await ep.show_result(result(5))
        first = ep.pid
        assert first is not None
        os.kill(first, signal.SIGKILL)
        await _until(lambda: ep.restarts == 1 and len(calls(tmp_path / "calls.jsonl")) >= 6)
        await ep.show_result(result(6))  # the new child takes calls as before
        await _until(lambda: len(calls(tmp_path / "calls.jsonl")) >= 7)
        after = [c["call"] for c in calls(tmp_path / "calls.jsonl") if c["pid"] == ep.pid]
        assert after == ["start", "show_status", "show_result", "show_result"]
    finally:
        await ep.aclose()
    err = capfd.readouterr().err
    assert '"event": "fieldbus_process_not_shown"' in err and "recording does not take restore_counts" in err
    assert "fieldbus_child_call_failed" not in err  # an optional call, not the endpoint's bug


async def test_a_child_that_hangs_is_named_killed_and_replaced(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    configure_logging("info", "json")
    ep = endpoint(tmp_path, hang_on="show_status", call_timeout_s=0.5)
    await ep.start(lambda e: None)
    try:
        first = ep.pid
        t0 = time.monotonic()
        await ep.show_status(IDLE)  # no error for the hub: the status is kept for the next child
        assert 0.5 <= time.monotonic() - t0 < 5
        await _until(lambda: ep.restarts == 1)
        assert ep.pid != first and first is not None and not _alive(first)
    finally:
        await ep.aclose()  # the new child hangs on the status shown to it again: it is killed too
    err = capfd.readouterr().err
    assert '"event": "fieldbus_process_hung"' in err and '"call": "show_status"' in err


async def test_a_call_under_way_when_the_child_dies_is_kept_not_an_error(tmp_path: Path) -> None:
    ep = endpoint(tmp_path, die_on="show_result")
    await ep.start(lambda e: None)
    try:
        await ep.show_result(result(5))  # the child dies in it: the hub is not told, the result kept
        await _until(lambda: ep.restarts >= 1)
        # The new child is shown the result first, and dies of it again: restarted once more.
        await _until(lambda: ep.restarts >= 2)
        assert [c["sequence"] for c in calls(tmp_path / "calls.jsonl") if c["call"] == "show_result"][:2] == [
            5,
            5,
        ]
    finally:
        await ep.aclose()


async def test_a_child_that_dies_while_starting_fails_the_start(tmp_path: Path) -> None:
    ep = endpoint(tmp_path, die_on="start")
    with pytest.raises(FieldbusError, match=r"^recording: its process ended \(exit code 9\)$"):
        await ep.start(lambda e: None)
    assert ep.pid is None and ep.restarts == 0


async def test_stray_prints_in_the_child_do_not_reach_the_frames(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    ep = endpoint(tmp_path, chatty=True)
    await ep.start(lambda e: None)
    await ep.show_result(result(1))
    await ep.aclose()
    assert [c["call"] for c in calls(tmp_path / "calls.jsonl")] == ["start", "show_result", "aclose"]
    assert "a stray print during show_result" in capfd.readouterr().err


@pytest.mark.parametrize("held", [True, False])
async def test_virtual_time_stands_still_while_the_child_works_when_held(tmp_path: Path, held: bool) -> None:
    clock = VirtualClock(time_scale=0.0)
    ep = endpoint(tmp_path, slow_s=0.2, hold=(lambda: hold_time(clock)) if held else contextlib.nullcontext)
    await ep.start(lambda e: None)
    sleeper = asyncio.create_task(clock.sleep(100.0))
    try:
        await asyncio.sleep(0)
        await ep.show_status(IDLE)  # a pipe round trip to another process: real work, like a socket's
        assert (clock.now(), sleeper.done()) == ((0.0, False) if held else (100.0, True))
    finally:
        sleeper.cancel()
        await ep.aclose()


# --- the child on its own: the station gone, bad frames -----------------------------------------


def _child(tmp_path: Path) -> subprocess.Popen[bytes]:
    init = Init(BUILDER, {"record": str(tmp_path / "calls.jsonl")}, "recording", list(sys.path))
    proc = subprocess.Popen(
        [sys.executable, "-m", "edge.fieldbus.process_child"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    assert proc.stdin is not None
    proc.stdin.write(encode(init))
    proc.stdin.flush()
    return proc


def test_the_child_exits_at_once_when_the_station_is_gone(tmp_path: Path) -> None:
    proc = _child(tmp_path)
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write(encode(Call(1, "start")))
    proc.stdin.flush()
    header = proc.stdout.read(4)
    assert header and pickle.loads(proc.stdout.read(int.from_bytes(header, "big"))).error is None
    t0 = time.monotonic()
    proc.stdin.close()  # as a kill -9 of the station closes it
    assert proc.wait(timeout=10) == 0 and time.monotonic() - t0 < 5
    assert [c["call"] for c in calls(tmp_path / "calls.jsonl")] == ["start"], "no close: it just went"


@pytest.mark.parametrize(
    ("garbage", "said"),
    [
        (b"\x00\x00\x00\x05hello", "a 5-byte frame is not a message"),
        ((MAX_FRAME_BYTES + 1).to_bytes(4, "big"), f"over the {MAX_FRAME_BYTES}-byte limit"),
        (encode(["not", "a", "message"]), "a frame holds a list, not a message"),
        (b"\x00\x00\x01\x00abc", "the stream ended 3 of 256 bytes into a frame"),
    ],
)
def test_the_child_names_a_bad_frame_in_one_line_and_exits(tmp_path: Path, garbage: bytes, said: str) -> None:
    proc = _child(tmp_path)
    out, err = proc.communicate(garbage, timeout=30)
    assert proc.returncode == EXIT_BAD_FRAME and out == b""
    line = err.decode().strip().splitlines()[-1]
    assert (
        line.startswith("edge.fieldbus.process_child: ") and said in line and "Traceback" not in err.decode()
    )


async def test_read_frame_names_each_way_a_stream_goes_wrong() -> None:
    async def first(data: bytes) -> object:
        reader = asyncio.StreamReader()
        reader.feed_data(data)
        reader.feed_eof()
        return await read_frame(reader)

    assert await first(b"") is None  # a clean end, between frames
    assert await first(encode(Call(1, "start"))) == Call(1, "start")
    with pytest.raises(FrameError, match="the stream ended 2 bytes into a frame header"):
        await first(b"\x00\x00")
    with pytest.raises(FrameError, match="not a message: UnpicklingError"):
        await first(b"\x00\x00\x00\x03abc")
    with pytest.raises(FrameError, match="over the 16777216-byte limit"):
        encode(b"x" * (MAX_FRAME_BYTES + 1))


def _gone(pid: int) -> bool:
    """No such process, or a zombie nobody has reaped yet (a container's init may not)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_the_kernel_ends_the_child_with_the_station_even_while_its_stdin_stays_open() -> None:
    r, w = os.pipe()  # the child's stdin, held open here: only the parent-death signal can end it now
    station = subprocess.Popen(
        [sys.executable, "-c",
         "import os, subprocess, sys, time; fd = int(sys.argv[1]); "
         "p = subprocess.Popen([sys.executable, '-m', 'edge.fieldbus.process_child', str(os.getpid())], "
         "stdin=fd, pass_fds=(fd,)); print(p.pid, flush=True); time.sleep(120)", str(r)],
        stdout=subprocess.PIPE, pass_fds=(r,),
    )  # fmt: skip
    try:
        assert station.stdout is not None
        child = int(station.stdout.readline())
        time.sleep(0.5)
        assert not _gone(child), "it waits for its first frame"
        station.kill()  # kill -9 of the station
        station.wait()
        deadline = time.monotonic() + 10
        while not _gone(child):
            assert time.monotonic() < deadline, "the child outlived the station"
            time.sleep(0.05)
    finally:
        os.close(r)
        os.close(w)
        station.kill()
        station.wait()
