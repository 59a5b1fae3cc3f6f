"""The hints in the technician's refusals: searched in the PackML tables, never written per case."""

from __future__ import annotations

import pytest

from edge.controller.recovery import (
    command_hint,
    command_path,
    mode_change_hint,
    move_hint,
    recovery_hint,
    settled,
)
from edge.packml import MODE_COMMANDS, TRANSITIONS, Command, MoveKind, PackMLMachine, State, UnitMode

P, M, MAN = UnitMode.PRODUCTION, UnitMode.MAINTENANCE, UnitMode.MANUAL


def test_acting_states_settle_where_their_work_leads() -> None:
    assert settled(State.CLEARING) is State.STOPPED
    assert settled(State.RESETTING) is State.IDLE
    assert settled(State.STARTING) is State.EXECUTE  # Execute runs bags until commanded
    assert settled(State.ABORTED) is State.ABORTED


def test_a_latched_fault_is_cleared_then_reset() -> None:
    assert command_hint(State.ABORTED, M, Command.RESET) == (
        "in Aborted (unit mode Maintenance): run `edge clear`, then `edge reset`"
    )
    assert move_hint(State.ABORTED, M, MoveKind.HOME) == (
        "in Aborted (unit mode Maintenance): run `edge clear`, then `edge reset`, then `edge home`"
    )
    assert (
        recovery_hint(State.ABORTED, P)
        == "in Aborted (unit mode Production): run `edge clear`, then `edge reset`"
    )


def test_a_move_outside_maintenance_switches_the_mode_where_the_state_allows_it() -> None:
    assert move_hint(State.ABORTED, P, MoveKind.HOME) == (
        "in Aborted (unit mode Production): run `edge unit-mode maintenance`, then `edge clear`, "
        "then `edge reset`, then `edge home`"
    )
    assert move_hint(State.EXECUTE, P, MoveKind.JOG) == (
        "in Execute (unit mode Production): run `edge stop`, then `edge unit-mode maintenance`, "
        "then `edge reset`, then `edge jog`"
    )
    assert mode_change_hint(State.EXECUTE, P, M) == (
        "in Execute (unit mode Production): run `edge stop`, then `edge unit-mode maintenance`"
    )


def test_a_command_outside_its_unit_mode_names_the_mode_that_takes_it() -> None:
    assert command_hint(State.IDLE, MAN, Command.START) == (
        "in Idle (unit mode Manual): run `edge unit-mode production`, then `edge start`"
    )


def test_an_acting_state_is_waited_for() -> None:
    assert move_hint(State.RESETTING, M, MoveKind.JOG) == (
        "Resetting is still running: wait for it to end in Idle, then run `edge jog`"
    )
    assert recovery_hint(State.RESETTING, P) == "Resetting is still running: wait for it to end in Idle"
    assert recovery_hint(State.IDLE, P) is None and recovery_hint(State.EXECUTE, M) is None


@pytest.mark.parametrize("mode", list(UnitMode))
@pytest.mark.parametrize("state", list(State))
def test_every_path_the_search_finds_is_legal_in_the_machine(state: State, mode: UnitMode) -> None:
    """Walk each hint's commands on a real machine: every step legal, and the goal reached."""
    for goal_cmd in Command:
        path = command_path(
            state, mode, lambda s, c=goal_cmd: c in MODE_COMMANDS[mode] and (s, c) in TRANSITIONS
        )
        if path is None:  # only a command the unit mode never takes is out of reach
            assert goal_cmd not in MODE_COMMANDS[mode]
            continue
        machine = PackMLMachine(settled(state), mode)
        for cmd in path:
            machine.command(cmd)
            while machine.state is not settled(machine.state):
                machine.state_complete()
        machine.command(goal_cmd)  # legal now: IllegalCommand would fail the test
