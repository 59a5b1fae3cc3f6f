"""What to do next: the technician's commands that lead from the station's state to one where a
refused request is legal, searched in `edge.packml`'s tables (never written per case).

Pure: states and modes in, a hint out.  A hint reads like::

    in Aborted (unit mode Maintenance): run `edge clear`, then `edge reset`, then `edge home`

The search steps only through commands (the acting states finish by themselves, so each command
leads to the settled state its acting state ends in) and prefers the fewest commands.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from edge.packml import (
    ACTING_STATES,
    MODE_CHANGE_STATES,
    MODE_COMMANDS,
    MODE_MOVES,
    SC,
    TRANSITIONS,
    Command,
    MoveKind,
    State,
    UnitMode,
)

SETTLED_STATES: frozenset[State] = (frozenset(State) - ACTING_STATES) | {State.EXECUTE}
"""States the station stays in until commanded (Execute runs bags until told otherwise)."""


def settled(state: State) -> State:
    """The state ``state`` ends in once its acting work is done (itself if it waits)."""
    seen = {state}
    while state not in SETTLED_STATES:
        state = TRANSITIONS[(state, SC)]
        if state in seen:  # the table has no such loop; guard the search anyway
            break
        seen.add(state)
    return state


def cli_command(cmd: Command) -> str:
    """The `edge` command line that sends ``cmd``."""
    return f"`edge {cmd.name.lower()}`"


def mode_command(mode: UnitMode) -> str:
    return f"`edge unit-mode {mode.name.lower()}`"


def command_path(state: State, mode: UnitMode, goal: Callable[[State], bool]) -> list[Command] | None:
    """The fewest commands that lead from ``state`` to a settled state meeting ``goal`` in unit mode
    ``mode`` (``[]`` if it already does), or ``None`` if none do."""
    start = settled(state)
    paths: dict[State, list[Command]] = {start: []}
    queue = deque([start])
    while queue:
        here = queue.popleft()
        if goal(here):
            return paths[here]
        for cmd in Command:
            if cmd not in MODE_COMMANDS[mode] or (here, cmd) not in TRANSITIONS:
                continue
            there = settled(TRANSITIONS[(here, cmd)])
            if there not in paths:
                paths[there] = [*paths[here], cmd]
                queue.append(there)
    return None


def _phrase(state: State, mode: UnitMode, steps: list[str]) -> str:
    where = f"in {state.name.title()}"
    if state not in SETTLED_STATES:
        where = f"{state.name.title()} is still running: wait for it to end in {settled(state).name.title()}"
        if not steps:
            return where
        return f"{where}, then run {', then '.join(steps)}"
    if not steps:
        return f"{where}: nothing to do first"
    return f"{where} (unit mode {mode.name.title()}): run {', then '.join(steps)}"


def _route(
    state: State, mode: UnitMode, legal_in: Callable[[UnitMode, State], bool], last: str
) -> str | None:
    """Steps to where ``legal_in(mode, state)`` holds: in ``mode`` if it can, else switching to the
    first other unit mode (in PackTags order) that leads there; ``None`` if none does."""
    path = command_path(state, mode, lambda s: legal_in(mode, s))
    if path is not None:
        return _phrase(state, mode, [cli_command(c) for c in path] + [last])
    to_switch = command_path(state, mode, lambda s: s in MODE_CHANGE_STATES)
    if to_switch is None:
        return None
    after = settled(state)
    for c in to_switch:
        after = settled(TRANSITIONS[(after, c)])
    for m in UnitMode:
        rest = command_path(after, m, lambda s, m=m: legal_in(m, s))  # type: ignore[misc]
        if m is mode or rest is None:
            continue
        steps = [cli_command(c) for c in to_switch] + [mode_command(m)] + [cli_command(c) for c in rest]
        return _phrase(state, mode, [*steps, last])
    return None


def command_hint(state: State, mode: UnitMode, cmd: Command) -> str:
    """What to do so that ``cmd`` is accepted, from ``state`` in ``mode``."""
    hint = _route(
        state, mode, lambda m, s: cmd in MODE_COMMANDS[m] and (s, cmd) in TRANSITIONS, cli_command(cmd)
    )
    return hint or f"no command sequence makes {cmd.name.title()} legal from {state.name.title()}"


def move_hint(state: State, mode: UnitMode, kind: MoveKind) -> str:
    """What to do so that a ``kind`` move (`edge home`, `edge jog`, ...) is allowed."""
    hint = _route(state, mode, lambda m, s: s in MODE_MOVES[m].get(kind, frozenset()), f"`edge {kind.value}`")
    return hint or f"{kind.value} moves are not allowed from {state.name.title()} in any unit mode"


def recovery_hint(state: State, mode: UnitMode) -> str | None:
    """How to bring the station back to Idle (ready to start), or ``None`` if it is in Idle or Execute."""
    if settled(state) in (State.IDLE, State.EXECUTE):
        return None if state in SETTLED_STATES else _phrase(state, mode, [])
    path = command_path(state, mode, lambda s: s is State.IDLE)
    if path is None:
        return None
    return _phrase(state, mode, [cli_command(c) for c in path])


def mode_change_hint(state: State, mode: UnitMode, new: UnitMode) -> str:
    """What to do so that the unit mode may change to ``new``."""
    path = command_path(state, mode, lambda s: s in MODE_CHANGE_STATES)
    if path is None:
        return f"the unit mode cannot change from {state.name.title()}"
    return _phrase(state, mode, [cli_command(c) for c in path] + [mode_command(new)])


__all__ = [
    "SETTLED_STATES",
    "command_hint",
    "command_path",
    "mode_change_hint",
    "move_hint",
    "recovery_hint",
    "settled",
]
