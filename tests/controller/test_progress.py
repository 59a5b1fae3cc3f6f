"""`edge run --sim`'s progress line names the station's phase, before the first bag as well."""

from __future__ import annotations

import asyncio
import io
import re
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

from rich.console import Console

from edge.controller.progress import PHASE_WORDS, run_with_progress, station_phase
from edge.controller.sequencer import Phase
from edge.packml import State


def _station(state: State, phase: Phase = Phase.READY) -> SimpleNamespace:
    return SimpleNamespace(machine=SimpleNamespace(state=state), sequencer=SimpleNamespace(phase=phase))


def test_the_phase_in_words_from_start_to_measuring() -> None:
    assert station_phase(SimpleNamespace()) == "starting: servers and measurement worker"
    assert station_phase(SimpleNamespace(station=_station(State.RESETTING))) == "resetting: homing the rig"
    assert station_phase(SimpleNamespace(station=_station(State.IDLE))) == "idle, waiting for Start"
    assert station_phase(SimpleNamespace(station=_station(State.EXECUTE))) == "waiting for bag"
    assert station_phase(SimpleNamespace(station=_station(State.EXECUTE, Phase.MEASURING))) == "measuring"
    assert station_phase(SimpleNamespace(station=_station(State.COMPLETE))) == "complete"


def test_every_cycle_phase_has_its_words() -> None:
    assert set(PHASE_WORDS) == {p.value for p in Phase}


@dataclass
class ScriptedSim:
    """Goes through the start-up states, then measures one bag; each step held for a few ticks."""

    tick_s: float
    station: Any = None

    async def run(self, on_progress: Callable[[int], None] | None = None) -> str:
        await asyncio.sleep(self.tick_s * 3)
        for state, phase in ((State.RESETTING, Phase.READY), (State.EXECUTE, Phase.READY),
                             (State.EXECUTE, Phase.MEASURING)):  # fmt: skip
            self.station = _station(state, phase)
            await asyncio.sleep(self.tick_s * 3)
        assert on_progress is not None
        on_progress(1)
        await asyncio.sleep(self.tick_s * 3)
        return "summary"


def test_the_progress_line_shows_each_phase_before_and_during_the_first_bag() -> None:
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=120, color_system=None)
    sim = ScriptedSim(tick_s=0.02)
    got = asyncio.run(run_with_progress(sim, 1, True, console=console, interval_s=0.02))
    assert got == "summary"
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out.getvalue())
    phases = ["starting: servers", "resetting: homing", "waiting for bag", "measuring"]
    assert [p for p in phases if p in text] == phases
    assert "0/1" in text and "1/1" in text


def test_without_progress_the_run_is_left_alone() -> None:
    class Quiet:
        async def run(self, on_progress: Any = None) -> str:
            assert on_progress is None
            return "summary"

    assert asyncio.run(run_with_progress(Quiet(), None, False)) == "summary"
