"""`edge run --sim`'s progress line: bags done, and the station's phase in words beside them."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

#: What the progress line says in a PackML state other than Execute (before the first bag, mostly).
STATE_WORDS: dict[str, str] = {
    "STOPPED": "stopped, waiting for Reset",
    "RESETTING": "resetting: homing the rig",
    "IDLE": "idle, waiting for Start",
    "STARTING": "starting",
    "ABORTING": "aborting",
    "ABORTED": "aborted (a fault: edge status)",
    "CLEARING": "clearing the fault",
    "STOPPING": "stopping",
    "HELD": "held",
    "SUSPENDED": "suspended",
}

#: What it says in Execute, by the cycle's phase.
PHASE_WORDS: dict[str, str] = {
    "ready": "waiting for bag",
    "journal_arrival": "bag arrived",
    "check_permissives": "checking the interlocks",
    "wait_conveyor": "waiting for the conveyor to stop",
    "homing": "homing",
    "moving": "moving",
    "capturing": "capturing",
    "parking": "parking",
    "measuring": "measuring",
    "journal_result": "recording the result",
    "publishing": "publishing",
    "wait_ack": "waiting for the PLC's ack",
}


def station_phase(sim: Any) -> str:
    """The station's phase in words, for the progress line: "starting" until the station exists,
    then its PackML state, and in Execute the cycle's phase ("waiting for bag", "measuring")."""
    station = getattr(sim, "station", None)
    if station is None:
        return "starting: servers and measurement worker"
    state = station.machine.state.name
    if state != "EXECUTE":
        return STATE_WORDS.get(state, state.lower())
    phase = station.sequencer.phase.value
    return PHASE_WORDS.get(phase, phase.replace("_", " "))


async def _follow_phase(bar: Any, task: Any, sim: Any, interval_s: float) -> None:
    """Keep the progress line's phase current until cancelled."""
    while True:
        bar.update(task, phase=station_phase(sim), refresh=True)
        await asyncio.sleep(interval_s)


async def run_with_progress(
    sim: Any, bags: int | None, progress: bool, *, console: Any = None, interval_s: float = 0.2
) -> Any:
    """``sim.run()``; with ``progress``, a Rich bar of bags done and the station's phase beside it."""
    if not progress:
        return await sim.run()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]bags"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[phase]}"),
        transient=True,
        console=console,
    ) as bar:
        task = bar.add_task("bags", total=bags, phase=station_phase(sim))
        follow = asyncio.ensure_future(_follow_phase(bar, task, sim, interval_s))
        try:
            return await sim.run(on_progress=lambda n: bar.update(task, completed=n))
        finally:
            follow.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await follow
