"""Logging setup: lines go to the stderr of the moment, in JSON off a TTY."""

from __future__ import annotations

import io
import json
import sys

import pytest

from edge.log import configure_logging, get_logger


def test_lines_follow_stderr_when_it_is_swapped_and_a_closed_one_is_harmless(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    first, second = io.StringIO(), io.StringIO()
    monkeypatch.setattr(sys, "stderr", first)
    configure_logging("info", "json")
    get_logger("test").info("one", n=1)
    first.close()  # as a CLI runner closes its captured stream after a command
    monkeypatch.setattr(sys, "stderr", second)
    get_logger("test").info("two", n=2)
    line = json.loads(second.getvalue())
    assert (line["event"], line["n"], line["component"], line["level"]) == ("two", 2, "test", "info")
    configure_logging("warning")


def test_an_explicit_stream_and_the_level_filter() -> None:
    out = io.StringIO()
    configure_logging("warning", "json", stream=out)
    log = get_logger("test")
    log.info("hidden")
    log.warning("shown", why="level")
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    assert [x["event"] for x in lines] == ["shown"]
    configure_logging("warning")
