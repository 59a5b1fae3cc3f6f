"""PackML (ISA-TR88.00.02) numbering, PackTags style, and the pure state machine built on it.

The enumerations (`State`, `Command`, `UnitMode`) are the numbers the PLC and SCADA see; every room
shares them.  Below them is the machine, h11-style: every rule that affects the state is a data
table here, and `PackMLMachine` only looks rules up; it does no I/O, no logging and no waiting.

How the station controller drives it::

    machine = PackMLMachine()                 # STOPPED, PRODUCTION
    machine.command(Command.RESET)            # -> RESETTING: controller homes the rig ...
    machine.state_complete()                  # ... and reports it done -> IDLE
    machine.command(Command.START)            # -> STARTING -> (state_complete) -> EXECUTE
    check_move(machine.mode, machine.state, MoveKind.CAPTURE)   # raises IllegalMove when not allowed
    machine.command(Command.ABORT)            # from any state but ABORTING/ABORTED

`command` and `state_complete` return the `Transition` taken; an illegal one raises `IllegalCommand`
naming the command and the state, and leaves the state unchanged.  The acting states (the ones ending
in "-ing", and EXECUTE) leave only by `state_complete()` or by a command.  `python -m edge.packml
--markdown` renders docs/packml.md from these same tables (``--dot`` and ``--mermaid`` print just the
diagram).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum, IntEnum

from edge.errors import EdgeError


class State(IntEnum):
    """PackTags StateCurrent."""

    CLEARING = 1
    STOPPED = 2
    STARTING = 3
    IDLE = 4
    SUSPENDED = 5
    EXECUTE = 6
    STOPPING = 7
    ABORTING = 8
    ABORTED = 9
    HOLDING = 10
    HELD = 11
    UNHOLDING = 12
    SUSPENDING = 13
    UNSUSPENDING = 14
    RESETTING = 15
    COMPLETING = 16
    COMPLETE = 17


class Command(IntEnum):
    """PackTags CntrlCmd."""

    RESET = 1
    START = 2
    STOP = 3
    HOLD = 4
    UNHOLD = 5
    SUSPEND = 6
    UNSUSPEND = 7
    ABORT = 8
    CLEAR = 9


class UnitMode(IntEnum):
    """PackTags UnitMode (the three this station uses)."""

    PRODUCTION = 1
    MAINTENANCE = 2
    MANUAL = 3


class StateComplete(Enum):
    """The "state complete" event (SC): an acting state finished its work."""

    SC = "SC"


SC = StateComplete.SC

Trigger = Command | StateComplete


class MoveKind(Enum):
    """What a commanded rig motion is for; unit modes allow different kinds."""

    HOME = "home"  # the homing sequence
    CAPTURE = "capture"  # automatic moves to the capture angles
    JOG = "jog"  # a technician's small move
    CALIBRATE = "calibrate"  # moves of a calibration routine


class CommandRefusal(IntEnum):
    """Why a command was refused, as the fieldbus reports it (0: it was not refused)."""

    NONE = 0
    UNKNOWN_COMMAND = 1  # the value is not a PackML command
    NOT_IN_UNIT_MODE = 2  # the unit mode does not offer the command
    NOT_IN_STATE = 3  # the command has no transition from the current state

    @property
    def text(self) -> str:
        return _REFUSAL_TEXT[self]


_REFUSAL_TEXT = {
    CommandRefusal.NONE: "accepted",
    CommandRefusal.UNKNOWN_COMMAND: "not a PackML command",
    CommandRefusal.NOT_IN_UNIT_MODE: "not allowed in the current unit mode",
    CommandRefusal.NOT_IN_STATE: "not legal in the current state",
}


class IllegalCommand(EdgeError, ValueError):
    """A command (or state-complete event) that is not legal in the current state or unit mode."""

    def __init__(
        self,
        message: str,
        trigger: Trigger | int,
        state: State,
        mode: UnitMode,
        refusal: CommandRefusal = CommandRefusal.NOT_IN_STATE,
    ) -> None:
        super().__init__(message)
        self.trigger = trigger
        self.state = state
        self.mode = mode
        self.refusal = refusal


class IllegalModeChange(EdgeError, ValueError):
    """A unit-mode change that is unknown or not allowed in the current state."""


class IllegalMove(EdgeError, ValueError):
    """A rig motion that the unit mode does not allow in the current state."""


ACTING_STATES: frozenset[State] = frozenset(
    {
        State.CLEARING,
        State.STARTING,
        State.EXECUTE,
        State.STOPPING,
        State.ABORTING,
        State.HOLDING,
        State.UNHOLDING,
        State.SUSPENDING,
        State.UNSUSPENDING,
        State.RESETTING,
        State.COMPLETING,
    }
)
"""States that do work and leave on `state_complete()`; the rest wait for a command."""

WAIT_STATES: frozenset[State] = frozenset(State) - ACTING_STATES

# Stop is accepted everywhere inside the Stop superstate's scope: every state except the stop and
# abort families (Clearing belongs to the abort family: it leads to Stopped by itself).
_STOPPABLE: tuple[State, ...] = tuple(
    s
    for s in State
    if s not in {State.STOPPING, State.STOPPED, State.ABORTING, State.ABORTED, State.CLEARING}
)
_ABORTABLE: tuple[State, ...] = tuple(s for s in State if s not in {State.ABORTING, State.ABORTED})

TRANSITIONS: Mapping[tuple[State, Trigger], State] = {
    # state complete: every acting state has exactly one way out when its work is done
    (State.RESETTING, SC): State.IDLE,
    (State.STARTING, SC): State.EXECUTE,
    (State.EXECUTE, SC): State.COMPLETING,
    (State.COMPLETING, SC): State.COMPLETE,
    (State.HOLDING, SC): State.HELD,
    (State.UNHOLDING, SC): State.EXECUTE,
    (State.SUSPENDING, SC): State.SUSPENDED,
    (State.UNSUSPENDING, SC): State.EXECUTE,
    (State.STOPPING, SC): State.STOPPED,
    (State.ABORTING, SC): State.ABORTED,
    (State.CLEARING, SC): State.STOPPED,
    # operator / PLC commands
    (State.STOPPED, Command.RESET): State.RESETTING,
    (State.COMPLETE, Command.RESET): State.RESETTING,
    (State.IDLE, Command.START): State.STARTING,
    (State.EXECUTE, Command.HOLD): State.HOLDING,
    (State.HELD, Command.UNHOLD): State.UNHOLDING,
    (State.EXECUTE, Command.SUSPEND): State.SUSPENDING,
    (State.SUSPENDED, Command.UNSUSPEND): State.UNSUSPENDING,
    (State.ABORTED, Command.CLEAR): State.CLEARING,
    **{(s, Command.STOP): State.STOPPING for s in _STOPPABLE},
    **{(s, Command.ABORT): State.ABORTING for s in _ABORTABLE},
}
"""(state, trigger) -> next state.  Anything not in this table is illegal."""

MODE_COMMANDS: Mapping[UnitMode, frozenset[Command]] = {
    UnitMode.PRODUCTION: frozenset(Command),
    UnitMode.MAINTENANCE: frozenset(Command),
    # Manual: the technician moves the rig by hand from Idle or Stopped; the unit never runs a cycle.
    UnitMode.MANUAL: frozenset({Command.RESET, Command.STOP, Command.ABORT, Command.CLEAR}),
}
"""Commands each unit mode accepts (a command outside its mode is illegal even if the state allows it)."""

MODE_MOVES: Mapping[UnitMode, Mapping[MoveKind, frozenset[State]]] = {
    UnitMode.PRODUCTION: {
        MoveKind.HOME: frozenset({State.RESETTING}),
        MoveKind.CAPTURE: frozenset({State.STARTING, State.EXECUTE}),
    },
    UnitMode.MAINTENANCE: {
        MoveKind.HOME: frozenset({State.RESETTING, State.IDLE, State.EXECUTE}),
        MoveKind.CAPTURE: frozenset({State.EXECUTE}),
        MoveKind.JOG: frozenset({State.IDLE, State.EXECUTE}),
        MoveKind.CALIBRATE: frozenset({State.EXECUTE}),
    },
    UnitMode.MANUAL: {
        MoveKind.HOME: frozenset({State.RESETTING, State.IDLE, State.STOPPED}),
        MoveKind.JOG: frozenset({State.IDLE, State.STOPPED}),
    },
}
"""Which motions each unit mode allows, and in which states.  Interlocks apply on top, always."""

MODE_CHANGE_STATES: frozenset[State] = frozenset({State.STOPPED, State.IDLE, State.ABORTED})
"""States in which the unit mode may be changed (never while an acting state runs)."""


class Work(Enum):
    """What the station does in an acting state before reporting it complete."""

    NOTHING = "nothing"
    RESET_AND_HOME = "reset_and_home"  # clear the interlock latch (refused while its cause holds), home
    STOP_RIG = "stop_rig"  # stop the rig, then let the bag under way finish
    TRIP_RIG = "trip_rig"  # stop and de-energise every axis at once
    CLEAR_LATCH = "clear_latch"  # reset the interlock latch; never moves
    FINISH_CYCLE = "finish_cycle"  # let the bag under way finish


ACTING_WORK: Mapping[State, Work] = {
    State.RESETTING: Work.RESET_AND_HOME,
    State.STARTING: Work.NOTHING,
    State.STOPPING: Work.STOP_RIG,
    State.ABORTING: Work.TRIP_RIG,
    State.CLEARING: Work.CLEAR_LATCH,
    State.HOLDING: Work.FINISH_CYCLE,
    State.SUSPENDING: Work.FINISH_CYCLE,
    State.UNHOLDING: Work.NOTHING,
    State.UNSUSPENDING: Work.NOTHING,
    State.COMPLETING: Work.FINISH_CYCLE,
}
"""The work of every acting state but Execute (whose work is the cycle itself)."""

FAULT_ABORT_EXEMPT: frozenset[State] = frozenset({State.ABORTING, State.ABORTED, State.CLEARING})
"""States a latched interlock fault does not abort: already aborting, or clearing the fault."""


def aborts_on_fault(state: State) -> bool:
    """Whether a latched interlock fault turns into Abort in ``state``."""
    return state not in FAULT_ABORT_EXEMPT


def on_work_failed(state: State) -> Command | None:
    """The command to apply when an acting state's work fails (Abort; nothing more once aborting)."""
    return None if state is State.ABORTING else Command.ABORT


@dataclass(frozen=True)
class Transition:
    """One step the machine took."""

    source: State
    trigger: Trigger
    target: State


def _trigger_name(trigger: Trigger) -> str:
    return "StateComplete" if isinstance(trigger, StateComplete) else trigger.name.title()


def _state_name(state: State) -> str:
    return state.name.title()


class PackMLMachine:
    """The unit's PackML state and unit mode; events in, transitions out, nothing else."""

    def __init__(self, state: State = State.STOPPED, mode: UnitMode = UnitMode.PRODUCTION) -> None:
        self._state = State(state)
        self._mode = UnitMode(mode)

    @property
    def state(self) -> State:
        return self._state

    @property
    def mode(self) -> UnitMode:
        return self._mode

    def allowed_commands(self) -> frozenset[Command]:
        """Commands legal right now (in this state and unit mode)."""
        return frozenset(c for c in MODE_COMMANDS[self._mode] if (self._state, c) in TRANSITIONS)

    def command(self, cmd: Command | int) -> Transition:
        """Apply a PackTags command; raise `IllegalCommand` (state unchanged) if it is not legal."""
        try:
            if isinstance(cmd, bool):
                raise ValueError(cmd)
            command = Command(cmd)
        except ValueError:
            raise IllegalCommand(
                f"{cmd!r} is not a PackML command (expected one of "
                f"{', '.join(f'{c.value}={c.name}' for c in Command)})",
                cmd,
                self._state,
                self._mode,
                CommandRefusal.UNKNOWN_COMMAND,
            ) from None
        if command not in MODE_COMMANDS[self._mode]:
            raise IllegalCommand(
                f"command {_trigger_name(command)} is not allowed in unit mode {self._mode.name.title()} "
                f"(state {_state_name(self._state)})",
                command,
                self._state,
                self._mode,
                CommandRefusal.NOT_IN_UNIT_MODE,
            )
        return self._fire(command)

    def state_complete(self) -> Transition:
        """Report that the current acting state finished its work."""
        return self._fire(SC)

    def _fire(self, trigger: Trigger) -> Transition:
        target = TRANSITIONS.get((self._state, trigger))
        if target is None:
            legal = sorted(_trigger_name(t) for (s, t) in TRANSITIONS if s is self._state)
            what = "state complete" if trigger is SC else f"command {_trigger_name(trigger)}"
            raise IllegalCommand(
                f"{what} is not legal in state {_state_name(self._state)} "
                f"(legal here: {', '.join(legal) or 'none'})",
                trigger,
                self._state,
                self._mode,
            )
        transition = Transition(self._state, trigger, target)
        self._state = target
        return transition

    def set_mode(self, mode: UnitMode | int) -> None:
        """Change the unit mode; only in `MODE_CHANGE_STATES`."""
        try:
            new = UnitMode(mode)
        except ValueError:
            raise IllegalModeChange(
                f"unit mode {mode!r} is not one of "
                f"{', '.join(f'{m.value}={m.name.title()}' for m in UnitMode)}"
            ) from None
        if new is self._mode:
            return
        if self._state not in MODE_CHANGE_STATES:
            raise IllegalModeChange(
                f"unit mode cannot change from {self._mode.name.title()} to {new.name.title()} in state "
                f"{_state_name(self._state)} (only in "
                f"{', '.join(_state_name(s) for s in sorted(MODE_CHANGE_STATES))})"
            )
        self._mode = new

    def __repr__(self) -> str:
        return f"PackMLMachine(state={self._state.name}, mode={self._mode.name})"


def check_move(mode: UnitMode, state: State, kind: MoveKind) -> None:
    """Raise `IllegalMove` unless unit mode ``mode`` allows motion ``kind`` in ``state``."""
    states = MODE_MOVES[mode].get(kind)
    if states is None:
        raise IllegalMove(f"{kind.value} moves are not allowed in unit mode {mode.name.title()}")
    if state not in states:
        raise IllegalMove(
            f"{kind.value} moves are not allowed in state {_state_name(state)} in unit mode "
            f"{mode.name.title()} (allowed in: {', '.join(_state_name(s) for s in sorted(states))})"
        )


# -- diagrams, drawn from the tables above ------------------------------------------------------


def _edges() -> list[tuple[State, str, State]]:
    """Every transition as (source, trigger label, target), in a stable order."""
    out: list[tuple[State, str, State]] = []
    for (src, trig), dst in TRANSITIONS.items():
        out.append((src, _trigger_name(trig), dst))
    return sorted(out, key=lambda e: (e[0].value, e[1], e[2].value))


def render_dot() -> str:
    """The state diagram as Graphviz DOT."""
    lines = [
        "digraph packml {",
        "  rankdir=LR;",
        '  node [shape=box, style="rounded"];',
    ]
    for s in State:
        style = ', style="rounded,filled", fillcolor="#e8f0fe"' if s in ACTING_STATES else ""
        lines.append(f'  {s.name} [label="{_state_name(s)} ({s.value})"{style}];')
    for src, label, dst in _edges():
        lines.append(f'  {src.name} -> {dst.name} [label="{label}"];')
    lines.append("}")
    return "\n".join(lines) + "\n"


def render_mermaid() -> str:
    """The state diagram as a Mermaid ``stateDiagram-v2``."""
    lines = ["stateDiagram-v2", f"  [*] --> {State.STOPPED.name}"]
    for s in State:
        lines.append(f"  {s.name} : {_state_name(s)} ({s.value})")
    for src, label, dst in _edges():
        lines.append(f"  {src.name} --> {dst.name} : {label}")
    lines.append("  classDef acting fill:#e8f0fe")
    lines.append(f"  class {','.join(s.name for s in State if s in ACTING_STATES)} acting")
    return "\n".join(lines) + "\n"


def render_markdown() -> str:
    """docs/packml.md: the diagram, the transition table and the unit-mode rules."""
    out = [
        "# PackML state machine",
        "",
        "<!-- Generated by `python -m edge.packml --markdown > docs/packml.md`; do not edit by hand. -->",
        "",
        "States and commands follow ISA-TR88.00.02 with PackTags numbering (the numbers in brackets are",
        "what the PLC and SCADA read in StateCurrent and write to CntrlCmd).  Shaded states are",
        "acting states: they leave on *StateComplete* when their work is done.  Abort is",
        "accepted in every state but Aborting and Aborted; Stop in every state outside the stop and",
        "abort families.  Any other command raises `IllegalCommand` and leaves the state unchanged.",
        "",
        "```mermaid",
        render_mermaid().rstrip("\n"),
        "```",
        "",
        "## Transitions",
        "",
        "| From | Trigger | To |",
        "|---|---|---|",
    ]
    for src, label, dst in _edges():
        out.append(f"| {_state_name(src)} ({src.value}) | {label} | {_state_name(dst)} ({dst.value}) |")
    out += ["", "## Unit modes", "", "| Mode | Commands accepted | Motions allowed (in states) |"]
    out.append("|---|---|---|")
    for mode in UnitMode:
        cmds = ", ".join(c.name.title() for c in sorted(MODE_COMMANDS[mode]))
        moves = "; ".join(
            f"{kind.value} ({', '.join(_state_name(s) for s in sorted(states))})"
            for kind, states in MODE_MOVES[mode].items()
        )
        out.append(f"| {mode.name.title()} ({mode.value}) | {cmds} | {moves} |")
    out += [
        "",
        "The unit mode may change only in "
        + ", ".join(_state_name(s) for s in sorted(MODE_CHANGE_STATES))
        + ".",
        "Every motion is also subject to the interlocks in [safety.md](safety.md); "
        "no unit mode relaxes them.",
        "",
    ]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    """``python -m edge.packml --dot|--mermaid|--markdown``: print a rendering of the tables."""
    parser = argparse.ArgumentParser(prog="python -m edge.packml", description=main.__doc__)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--dot", action="store_const", const=render_dot, dest="render")
    group.add_argument("--mermaid", action="store_const", const=render_mermaid, dest="render")
    group.add_argument("--markdown", action="store_const", const=render_markdown, dest="render")
    args = parser.parse_args(argv)
    sys.stdout.write(args.render())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
