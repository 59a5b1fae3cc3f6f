"""Progress of `edge home` and `edge capture`: a rewritten line on a terminal, plain lines off it."""

from __future__ import annotations

import asyncio
import io
from typing import Any

import pytest

from edge.errors import EdgeError
from edge.maintenance.progress import ProgressPrinter, progress_line, with_progress

pytestmark = pytest.mark.anyio

HOMING: dict[str, Any] = {
    "maintenance": {"job": "home", "step": "homing the rail"},
    "rig": {"angle_deg": -12.345, "state": "moving"},
}


def test_a_progress_line_has_the_step_the_angle_and_the_elapsed_time() -> None:
    assert progress_line("home", HOMING, 4.46) == "home: homing the rail, rail at -12.3 deg (moving), 4.5 s"
    # another job's step is not this one's; an old controller's status has no step at all
    assert progress_line("capture", HOMING, 1.0) == (
        "capture: waiting for the controller, rail at -12.3 deg (moving), 1.0 s"
    )
    assert progress_line("home", {}, 0.0) == "home: waiting for the controller, 0.0 s"


def test_on_a_terminal_the_line_is_rewritten_and_cleared_at_the_end() -> None:
    out = io.StringIO()
    p = ProgressPrinter(out, tty=True, columns=120)
    p.show("home", HOMING, 1.0)
    p.show("home", HOMING, 1.5)
    p.done()
    first = "home: homing the rail, rail at -12.3 deg (moving), 1.0 s"
    second = first.replace("1.0 s", "1.5 s")
    assert out.getvalue() == f"\r{first}\r{second}\r{' ' * len(second)}\r"


def test_on_a_narrow_terminal_the_rewritten_line_never_wraps() -> None:
    out = io.StringIO()
    p = ProgressPrinter(out, tty=True, columns=40)
    p.show("home", HOMING, 1.0)
    assert out.getvalue() == "\r" + "home: homing the rail, rail at -12.3 deg (moving), 1.0 s"[:39]


def test_off_a_terminal_a_line_when_the_step_changes_or_every_few_seconds() -> None:
    out = io.StringIO()
    p = ProgressPrinter(out, tty=False, plain_every_s=5.0)
    for t in (0.0, 0.5, 4.9, 5.0, 5.5):
        p.show("home", HOMING, t)
    p.show("home", {**HOMING, "maintenance": {"job": "home", "step": "settling"}}, 6.0)
    p.done()
    assert [line.rsplit(", ", 1)[1] for line in out.getvalue().splitlines()] == ["0.0 s", "5.0 s", "6.0 s"]


async def test_the_request_outcome_is_untouched_by_the_progress() -> None:
    polls: list[int] = []
    ticks = iter(range(100))

    async def poll() -> dict[str, Any]:
        polls.append(1)
        if len(polls) == 3:
            raise EdgeError("controller went away")  # the progress stops, the request goes on
        return HOMING

    async def request() -> str:
        await asyncio.sleep(0.05)
        raise EdgeError("home failed: stalled")

    out = io.StringIO()
    with pytest.raises(EdgeError, match="home failed: stalled"):
        await with_progress(
            "home",
            request(),
            poll,
            ProgressPrinter(out, tty=False),
            now=lambda: float(next(ticks)),
            poll_s=0.001,
        )
    assert len(polls) == 3 and out.getvalue().count("\n") >= 1
