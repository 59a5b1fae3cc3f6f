"""A reader in a child process: its answer, its errors, and its crashes and hangs as errors."""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from edge.vision.recordings import RecordingError, isolated
from edge.vision.recordings.isolated import run_isolated

FILE = Path("/data/view.db3")


def _ramp(n: int) -> NDArray[np.float32]:
    return np.arange(n, dtype=np.float32)


def _refuse(path: Path) -> None:
    raise RecordingError(f"{path}: the recording holds no depth frame")


def _bug() -> None:
    raise ValueError("a reader's own bug")


def _segfault() -> None:
    os.kill(os.getpid(), signal.SIGSEGV)


def _exit_quietly() -> None:
    os._exit(3)


def _crash_once(marker: Path) -> str:
    if not marker.exists():
        marker.touch()
        os.kill(os.getpid(), signal.SIGSEGV)
    return "read on the second try"


def _hang() -> None:
    time.sleep(60)


def _answer_then_hang_on_exit() -> str:
    threading.Thread(target=time.sleep, args=(60,)).start()  # not a daemon: the child cannot exit
    return "answered"


def test_the_childs_answer_comes_back_whole() -> None:
    got = run_isolated(_ramp, (1000,), FILE, "test SDK", 60.0)
    assert got.dtype == np.float32 and np.array_equal(got, np.arange(1000, dtype=np.float32))


def test_a_readers_refusal_is_raised_as_it_said_it() -> None:
    with pytest.raises(RecordingError, match="^" + re.escape(f"{FILE}: the recording holds no depth frame")):
        run_isolated(_refuse, (FILE,), FILE, "test SDK", 60.0)


def test_a_readers_bug_is_an_error_naming_it_not_a_lost_child() -> None:
    with pytest.raises(RecordingError, match=r"^ValueError: a reader's own bug$"):
        run_isolated(_bug, (), FILE, "test SDK", 60.0)


def test_a_crash_twice_is_an_error_naming_the_file_and_the_signal() -> None:
    with pytest.raises(RecordingError) as err:
        run_isolated(_segfault, (), FILE, "test SDK", 60.0)
    assert str(err.value) == f"{FILE}: the test SDK could not read it: it crashed (SIGSEGV) (tried 2 times)"


def test_an_exit_without_an_answer_is_an_error() -> None:
    with pytest.raises(RecordingError, match=re.escape("it exited with status 3 without answering")):
        run_isolated(_exit_quietly, (), FILE, "test SDK", 60.0)


def test_one_crash_is_tried_again_in_a_fresh_child(tmp_path: Path) -> None:
    marker = tmp_path / "crashed-once"
    assert run_isolated(_crash_once, (marker,), FILE, "test SDK", 60.0) == "read on the second try"
    assert marker.exists()


def test_a_hang_is_killed_and_is_an_error() -> None:
    t0 = time.monotonic()
    with pytest.raises(RecordingError, match=re.escape("it did not answer within 1 s (tried 2 times)")):
        run_isolated(_hang, (), FILE, "test SDK", 1.0)
    assert time.monotonic() - t0 < 30.0  # two tries of a second each, and the spawns


def test_an_answer_stands_when_the_child_will_not_exit_after_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(isolated, "STOP_GRACE_S", 0.5)
    t0 = time.monotonic()
    assert run_isolated(_answer_then_hang_on_exit, (), FILE, "test SDK", 60.0) == "answered"
    assert time.monotonic() - t0 < 30.0
