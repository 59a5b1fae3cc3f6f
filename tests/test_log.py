"""Logging setup: lines go to the stderr of the moment, in JSON off a TTY."""

from __future__ import annotations

import io
import json
import os
import sys
from pathlib import Path

import pytest

from edge.log import configure_logging, get_logger, sd_priority, under_journald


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


def test_library_lines_render_as_ours_and_asyncua_info_is_held_back() -> None:
    import logging

    out = io.StringIO()
    configure_logging("info", "json", stream=out)
    logging.getLogger("asyncua.server.server").info("New session created")  # chatty: held back
    logging.getLogger("asyncua.server.server").warning("Endpoints other than open requested")
    logging.getLogger("pymodbus.logging").error("Connection to (127.0.0.1, 502) failed")
    get_logger("test").info("ours")
    lines = [json.loads(x) for x in out.getvalue().splitlines()]  # every line is JSON
    assert [(x["component"], x["level"], x["event"]) for x in lines] == [
        ("asyncua.server.server", "warning", "Endpoints other than open requested"),
        ("pymodbus.logging", "error", "Connection to (127.0.0.1, 502) failed"),
        ("test", "info", "ours"),
    ]
    assert all("timestamp" in x for x in lines)
    configure_logging("warning")


def test_journal_priorities_prefix_every_line_ours_and_the_libraries() -> None:
    import logging

    out = io.StringIO()
    configure_logging("debug", "json", stream=out, journal="on")
    log = get_logger("test")
    log.debug("d")
    log.info("i")
    log.warning("w")
    log.error("e")
    logging.getLogger("pymodbus").warning("lib")
    got = [(line[: line.index(">") + 1], json.loads(line[line.index(">") + 1 :])["event"]) for line in
           out.getvalue().splitlines()]  # fmt: skip
    assert got == [("<7>", "d"), ("<6>", "i"), ("<4>", "w"), ("<3>", "e"), ("<4>", "lib")]
    configure_logging("warning")


def test_journal_priorities_off_and_auto_off_the_journal() -> None:
    out = io.StringIO()
    configure_logging("info", "json", stream=out, journal="off")
    get_logger("test").warning("w")
    configure_logging("info", "json", stream=out, journal="auto")  # a StringIO is not the journal
    get_logger("test").warning("w")
    assert [line[0] for line in out.getvalue().splitlines()] == ["{", "{"]
    configure_logging("warning")


def test_under_journald_matches_journal_stream_to_the_streams_device_and_inode(tmp_path: Path) -> None:
    with (tmp_path / "a").open("w") as a, (tmp_path / "b").open("w") as b:
        st = os.fstat(a.fileno())
        env = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        assert under_journald(a, env)
        assert not under_journald(b, env)  # stderr redirected elsewhere: not the journal any more
        assert not under_journald(a, {})
        assert not under_journald(a, {"JOURNAL_STREAM": "garbage"})
        assert not under_journald(io.StringIO(), env)  # no file descriptor


def test_sd_priorities_follow_syslog() -> None:
    assert [sd_priority(x) for x in ("critical", "error", "warning", "info", "debug", "WARNING")] == [
        2, 3, 4, 6, 7, 4,
    ]  # fmt: skip
    assert sd_priority("notice-me") == 6


def test_repeat_limiter_logs_the_first_then_once_per_period_with_the_count() -> None:
    from structlog.testing import capture_logs

    from edge.log import RepeatLimiter

    now = [100.0]
    limiter = RepeatLimiter(every_s=10.0, now=lambda: now[0])
    log = get_logger("test")
    with capture_logs() as logs:
        for _ in range(500):  # a loop failing at full speed for 5 s
            limiter.log(log, "warning", "poll_failed", error="refused")
            now[0] += 0.01
        assert limiter.held_back("poll_failed") == 499
        now[0] = 110.0
        assert limiter.log(log, "warning", "poll_failed", error="refused")
        assert limiter.log(log, "warning", "poll_failed", key="other peer", error="refused")
        assert limiter.clear("poll_failed") == 0
        assert limiter.log(log, "warning", "poll_failed", error="back again")
    assert [(e["event"], e.get("repeated"), e["error"]) for e in logs] == [
        ("poll_failed", None, "refused"),
        ("poll_failed", 499, "refused"),
        ("poll_failed", None, "refused"),
        ("poll_failed", None, "back again"),
    ]
    assert logs[1]["log_level"] == "warning"


def test_repeat_limiter_refuses_a_period_that_is_not_positive() -> None:
    from edge.log import RepeatLimiter

    with pytest.raises(ValueError, match="every_s must be > 0, got 0"):
        RepeatLimiter(every_s=0)
