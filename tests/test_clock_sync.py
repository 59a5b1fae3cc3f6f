"""Wall-clock sync status: the kernel's (adjtimex), a fixed one, and the cached checker the
station asks before stamping results."""

from __future__ import annotations

import sys
from typing import Any

import pytest
from structlog.testing import capture_logs

from edge.clock import (
    STA_UNSYNC,
    TIME_ERROR,
    CachedClockSync,
    FixedClockSync,
    KernelClockSync,
    system_clock_sync,
)
from edge.errors import ConfigError


class ScriptedAdjtimex:
    """Stands in for libc's adjtimex: writes a status and returns a clock state, as the kernel does."""

    def __init__(self, state: int, status: int) -> None:
        self.state, self.status, self.calls = state, status, 0

    def __call__(self, ref: Any) -> int:
        self.calls += 1
        ref._obj.status = self.status
        return self.state


class Counting:
    def __init__(self, answers: list[bool | OSError]) -> None:
        self.answers, self.calls = answers, 0

    def synced(self) -> bool:
        answer = self.answers[min(self.calls, len(self.answers) - 1)]
        self.calls += 1
        if isinstance(answer, OSError):
            raise answer
        return answer


@pytest.mark.skipif(sys.platform != "linux", reason="adjtimex(2) is Linux's")
def test_the_kernel_answers_without_privilege() -> None:
    assert isinstance(KernelClockSync().synced(), bool)


@pytest.mark.skipif(sys.platform != "linux", reason="adjtimex(2) is Linux's")
@pytest.mark.parametrize(
    ("state", "status", "synced"),
    [
        (0, 0, True),
        (TIME_ERROR, STA_UNSYNC, False),
        (0, STA_UNSYNC, False),
        (TIME_ERROR, 0, False),
        (1, 0x2001, True),
    ],
)
def test_kernel_sync_reads_time_error_and_sta_unsync(state: int, status: int, synced: bool) -> None:
    k = KernelClockSync()
    k._adjtimex = ScriptedAdjtimex(state, status)  # type: ignore[assignment]
    assert k.synced() is synced


@pytest.mark.skipif(sys.platform != "linux", reason="adjtimex(2) is Linux's")
def test_a_failing_adjtimex_is_an_os_error_naming_it() -> None:
    k = KernelClockSync()
    k._adjtimex = ScriptedAdjtimex(-1, 0)  # type: ignore[assignment]
    with pytest.raises(OSError, match="adjtimex failed"):
        k.synced()


def test_cached_sync_asks_at_start_then_once_a_period_and_logs_changes() -> None:
    t = [0.0]
    source = Counting([False, False, True])
    cached = CachedClockSync(source, period_s=10.0, now=lambda: t[0])
    with capture_logs() as logs:
        assert cached.synced() is False
        t[0] = 5.0
        assert cached.synced() is False and source.calls == 1, "cached within the period"
        t[0] = 10.0
        assert cached.synced() is False and source.calls == 2
        t[0] = 20.0
        assert cached.synced() is True and source.calls == 3
    assert [(e["event"], e["at_start"]) for e in logs] == [
        ("clock_not_synchronised", True),
        ("clock_synchronised", False),
    ]
    assert logs[0]["log_level"] == "warning"


def test_cached_sync_treats_an_unreadable_clock_as_not_synced() -> None:
    cached = CachedClockSync(Counting([OSError(1, "nope")]), period_s=0.0)
    with capture_logs() as logs:
        assert cached.synced() is False
    assert logs[0]["event"] == "clock_sync_unknown" and logs[0]["assumed"] == "not synchronised"


def test_bad_period_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"clock sync period_s = -1: must be a finite number >= 0"):
        CachedClockSync(FixedClockSync(), period_s=-1)


def test_fixed_sync_and_the_system_default() -> None:
    fixed = FixedClockSync(False)
    assert fixed.synced() is False
    fixed.value = True
    assert fixed.synced() is True
    system = system_clock_sync()
    assert isinstance(system.synced(), bool)
    expected = KernelClockSync if sys.platform == "linux" else FixedClockSync
    assert isinstance(system.source, expected)


def test_a_real_station_asks_the_kernel_and_the_simulated_one_stands_in_for_a_synced_clock() -> None:
    from edge.clock import MonotonicClock, system_clock_sync
    from edge.controller.assembly import HardwarePlant
    from edge.controller.sim_station import SimulatedStation

    assert HardwarePlant(clock=MonotonicClock()).clock_sync is system_clock_sync()
    assert SimulatedStation.clock_sync.synced()  # whatever this host's clock says
