"""The PackML machine driven directly: no I/O, every rule from the tables."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge import packml
from edge.errors import EdgeError
from edge.packml import (
    ACTING_STATES,
    MODE_COMMANDS,
    MODE_MOVES,
    SC,
    TRANSITIONS,
    WAIT_STATES,
    Command,
    IllegalCommand,
    IllegalModeChange,
    IllegalMove,
    MoveKind,
    PackMLMachine,
    State,
    Transition,
    UnitMode,
    check_move,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("key", "target"), list(TRANSITIONS.items()), ids=lambda v: str(v))
def test_every_legal_transition_in_the_table(key: tuple[State, object], target: State) -> None:
    source, trigger = key
    m = PackMLMachine(state=source, mode=UnitMode.PRODUCTION)
    t = m.state_complete() if trigger is SC else m.command(trigger)  # type: ignore[arg-type]
    assert t == Transition(source, trigger, target)  # type: ignore[arg-type]
    assert m.state is target


def test_illegal_commands_raise_and_leave_state_unchanged() -> None:
    checked = 0
    for state in State:
        for cmd in Command:
            if (state, cmd) in TRANSITIONS:
                continue
            m = PackMLMachine(state=state)
            with pytest.raises(IllegalCommand) as info:
                m.command(cmd)
            assert m.state is state
            assert info.value.state is state and info.value.trigger is cmd
            assert f"command {cmd.name.title()} is not legal in state {state.name.title()}" in str(info.value)
            checked += 1
    assert checked > 100  # most (state, command) pairs are illegal


def test_illegal_command_message_lists_what_is_legal() -> None:
    m = PackMLMachine(state=State.IDLE)
    with pytest.raises(IllegalCommand) as info:
        m.command(Command.UNHOLD)
    assert str(info.value) == "command Unhold is not legal in state Idle (legal here: Abort, Start, Stop)"
    assert isinstance(info.value, EdgeError) and isinstance(info.value, ValueError)


def test_abort_from_every_state_but_aborting_and_aborted() -> None:
    for state in State:
        m = PackMLMachine(state=state)
        if state in (State.ABORTING, State.ABORTED):
            with pytest.raises(IllegalCommand):
                m.command(Command.ABORT)
            assert m.state is state
        else:
            assert m.command(Command.ABORT).target is State.ABORTING


def test_stop_from_the_running_states_only() -> None:
    not_stoppable = {State.STOPPING, State.STOPPED, State.ABORTING, State.ABORTED, State.CLEARING}
    for state in State:
        m = PackMLMachine(state=state)
        if state in not_stoppable:
            with pytest.raises(IllegalCommand):
                m.command(Command.STOP)
        else:
            assert m.command(Command.STOP).target is State.STOPPING


def test_state_complete_drives_every_acting_state_and_no_wait_state() -> None:
    for state in ACTING_STATES:
        assert (state, SC) in TRANSITIONS
    for state in WAIT_STATES:
        m = PackMLMachine(state=state)
        with pytest.raises(IllegalCommand) as info:
            m.state_complete()
        assert str(info.value).startswith(f"state complete is not legal in state {state.name.title()}")
        assert m.state is state


def test_a_full_production_cycle() -> None:
    m = PackMLMachine()
    assert (m.state, m.mode) == (State.STOPPED, UnitMode.PRODUCTION)
    m.command(Command.RESET)
    m.state_complete()
    assert m.state is State.IDLE
    m.command(Command.START)
    m.state_complete()
    assert m.state is State.EXECUTE
    m.command(Command.HOLD)
    m.state_complete()
    m.command(Command.UNHOLD)
    m.state_complete()
    m.state_complete()  # Execute done -> Completing
    m.state_complete()
    assert m.state is State.COMPLETE
    m.command(Command.ABORT)
    m.state_complete()
    m.command(Command.CLEAR)
    m.state_complete()
    assert m.state is State.STOPPED


def test_commands_accept_packtags_integers_and_reject_unknown_ones() -> None:
    m = PackMLMachine()
    assert m.command(1).target is State.RESETTING  # 1 = Reset on the wire
    with pytest.raises(IllegalCommand) as info:
        m.command(42)
    assert str(info.value).startswith("42 is not a PackML command (expected one of 1=RESET, 2=START")
    with pytest.raises(IllegalCommand, match="True is not a PackML command"):
        m.command(True)
    assert m.state is State.RESETTING


def test_manual_mode_refuses_start_even_where_the_state_allows_it() -> None:
    m = PackMLMachine(state=State.IDLE, mode=UnitMode.MANUAL)
    with pytest.raises(IllegalCommand) as info:
        m.command(Command.START)
    assert str(info.value) == "command Start is not allowed in unit mode Manual (state Idle)"
    assert m.state is State.IDLE
    assert m.allowed_commands() == {Command.STOP, Command.ABORT}
    assert Command.START not in MODE_COMMANDS[UnitMode.MANUAL]


def test_mode_changes_only_in_resting_states() -> None:
    m = PackMLMachine(state=State.EXECUTE)
    with pytest.raises(IllegalModeChange) as info:
        m.set_mode(UnitMode.MAINTENANCE)
    assert str(info.value) == (
        "unit mode cannot change from Production to Maintenance in state Execute "
        "(only in Stopped, Idle, Aborted)"
    )
    assert m.mode is UnitMode.PRODUCTION
    m = PackMLMachine(state=State.STOPPED)
    m.set_mode(2)
    assert m.mode is UnitMode.MAINTENANCE
    with pytest.raises(IllegalModeChange, match=r"unit mode 7 is not one of 1=Production"):
        m.set_mode(7)


def test_move_rules_per_mode() -> None:
    check_move(UnitMode.PRODUCTION, State.EXECUTE, MoveKind.CAPTURE)
    check_move(UnitMode.MANUAL, State.IDLE, MoveKind.JOG)
    with pytest.raises(IllegalMove, match=r"^jog moves are not allowed in unit mode Production$"):
        check_move(UnitMode.PRODUCTION, State.EXECUTE, MoveKind.JOG)
    with pytest.raises(IllegalMove) as info:
        check_move(UnitMode.PRODUCTION, State.HELD, MoveKind.CAPTURE)
    assert str(info.value) == (
        "capture moves are not allowed in state Held in unit mode Production (allowed in: Starting, Execute)"
    )
    for mode, rules in MODE_MOVES.items():
        for states in rules.values():
            # no mode allows motion while stopping or aborting: those states must end motion
            assert not states & {State.STOPPING, State.ABORTING, State.ABORTED, State.HOLDING}, mode


def test_docs_packml_md_is_generated_from_the_tables() -> None:
    doc = (ROOT / "docs" / "packml.md").read_text(encoding="utf-8")
    assert doc == packml.render_markdown(), "docs/packml.md is stale: run python -m edge.packml --markdown"


def test_renderers_draw_every_transition(capsys: pytest.CaptureFixture[str]) -> None:
    dot = packml.render_dot()
    mermaid = packml.render_mermaid()
    assert dot.count(" -> ") == len(TRANSITIONS)
    assert mermaid.count(" --> ") == len(TRANSITIONS) + 1  # plus the initial-state arrow
    assert '  IDLE -> STARTING [label="Start"];' in dot
    assert packml.main(["--dot"]) == 0
    assert capsys.readouterr().out == dot


@settings(max_examples=200, deadline=None)
@given(st.lists(st.sampled_from([*Command, SC]), max_size=40), st.sampled_from(list(UnitMode)))
def test_any_trigger_sequence_follows_the_table_or_leaves_the_state_unchanged(
    triggers: list[object], mode: UnitMode
) -> None:
    m = PackMLMachine(mode=mode)
    for trig in triggers:
        before = m.state
        legal = (before, trig) in TRANSITIONS and (trig is SC or trig in MODE_COMMANDS[mode])
        try:
            t = m.state_complete() if trig is SC else m.command(trig)  # type: ignore[arg-type]
        except IllegalCommand:
            assert not legal and m.state is before
        else:
            assert legal and t.target is TRANSITIONS[(before, trig)] and m.state is t.target  # type: ignore[index]


def test_every_acting_state_but_execute_has_its_work() -> None:
    assert set(packml.ACTING_WORK) == ACTING_STATES - {State.EXECUTE}
    assert packml.ACTING_WORK[State.RESETTING] is packml.Work.RESET_AND_HOME
    assert packml.ACTING_WORK[State.ABORTING] is packml.Work.TRIP_RIG


def test_a_latched_fault_aborts_every_state_but_the_abort_family() -> None:
    exempt = {s for s in State if not packml.aborts_on_fault(s)}
    assert exempt == {State.ABORTING, State.ABORTED, State.CLEARING}
    for s in State:  # whatever it aborts, Abort is legal there
        if packml.aborts_on_fault(s):
            assert (s, Command.ABORT) in TRANSITIONS


def test_failed_work_aborts_unless_already_aborting() -> None:
    assert packml.on_work_failed(State.RESETTING) is Command.ABORT
    assert packml.on_work_failed(State.CLEARING) is Command.ABORT
    assert packml.on_work_failed(State.ABORTING) is None
