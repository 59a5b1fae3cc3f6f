"""The pure interlock rules: readings in, decisions and latches out."""

from __future__ import annotations

import pytest

from edge.faults import FaultCode
from edge.packml import MoveKind
from edge.safety.interlock import (
    FAULT_FOR,
    INPUT_PERMISSIVES,
    REQUIRED,
    Interlock,
    InterlockOpen,
    InterlockTripped,
    Permissive,
    Reading,
    ResetRefused,
)


def all_hold() -> dict[Permissive, Reading]:
    return {p: Reading(True, "ok") for p in INPUT_PERMISSIVES}


def with_(p: Permissive, detail: str) -> dict[Permissive, Reading]:
    snap = all_hold()
    snap[p] = Reading(False, detail)
    return snap


def test_every_kind_may_start_when_everything_holds() -> None:
    il = Interlock()
    for kind in MoveKind:
        il.check_start(all_hold(), kind)
        assert il.missing(all_hold(), kind) == []


@pytest.mark.parametrize("perm", INPUT_PERMISSIVES)
def test_each_missing_permissive_refuses_a_capture_move_without_latching(perm: Permissive) -> None:
    il = Interlock()
    with pytest.raises(InterlockOpen) as info:
        il.check_start(with_(perm, "input GPIO24 is inactive"), MoveKind.CAPTURE)
    assert str(info.value) == f"capture motion refused: {perm.value} does not hold (input GPIO24 is inactive)"
    assert info.value.code is FAULT_FOR[perm]
    assert il.latched is None


def test_homing_does_not_need_the_rig_homed_but_needs_everything_else() -> None:
    il = Interlock()
    il.check_start(with_(Permissive.RIG_HOMED, "rig not homed"), MoveKind.HOME)
    assert REQUIRED[MoveKind.HOME] == frozenset(Permissive) - {Permissive.RIG_HOMED}
    with pytest.raises(InterlockOpen, match="guard_closed does not hold"):
        il.check_start(with_(Permissive.GUARD_CLOSED, "open"), MoveKind.HOME)


def test_a_missing_reading_never_counts_as_holding() -> None:
    il = Interlock()
    snap = all_hold()
    del snap[Permissive.CONVEYOR_STOPPED]
    with pytest.raises(InterlockOpen, match=r"conveyor_stopped does not hold \(no reading\)"):
        il.check_start(snap, MoveKind.JOG)


def test_a_drop_during_motion_latches_the_first_cause_and_raises() -> None:
    il = Interlock()
    il.check_motion(all_hold(), MoveKind.CAPTURE, now_s=1.0)
    with pytest.raises(InterlockTripped) as info:
        il.check_motion(
            with_(Permissive.GUARD_CLOSED, "signal io.guard_closed = False"), MoveKind.CAPTURE, 2.0
        )
    assert info.value.code is FaultCode.GUARD_OPEN
    assert str(info.value) == (
        "interlock tripped: fault 102 (GUARD_OPEN): "
        "guard_closed dropped during motion: signal io.guard_closed = False"
    )
    latched = il.latched
    assert latched is not None and latched.at_s == 2.0
    # a second drop does not overwrite the first cause
    with pytest.raises(InterlockTripped):
        il.check_motion(with_(Permissive.ESTOP_HEALTHY, "e-stop"), MoveKind.CAPTURE, 3.0)
    assert il.latched is latched


def test_a_latched_fault_refuses_all_motion_including_homing() -> None:
    il = Interlock()
    il.latch(FaultCode.AXIS_STALL, "rail: stuck", 0.0)
    for kind in MoveKind:
        with pytest.raises(InterlockOpen) as info:
            il.check_start(all_hold(), kind)
        assert info.value.code is FaultCode.AXIS_STALL
        assert "no_latched_fault does not hold (fault 201 (AXIS_STALL): rail: stuck)" in str(info.value)


def test_reset_is_refused_while_the_cause_persists_and_clears_once_it_is_gone() -> None:
    il = Interlock()
    with pytest.raises(InterlockTripped):
        il.check_motion(with_(Permissive.ESTOP_HEALTHY, "input GPIO23 is inactive"), MoveKind.CAPTURE, 1.0)
    with pytest.raises(ResetRefused) as info:
        il.reset(with_(Permissive.ESTOP_HEALTHY, "input GPIO23 is inactive"))
    assert str(info.value) == "reset refused: estop_healthy does not hold (input GPIO23 is inactive)"
    assert il.latched is not None
    # the rig may have lost its home: reset does not wait for it (homing needs the latch cleared)
    cleared = il.reset(with_(Permissive.RIG_HOMED, "rig not homed"))
    assert cleared is not None and cleared.code is FaultCode.ESTOP_CHAIN_OPEN
    assert il.latched is None
    assert il.reset(all_hold()) is None  # nothing to clear is not an error
    assert il.reset(with_(Permissive.GUARD_CLOSED, "open")) is None  # nor while the guard is open


def test_an_open_estop_latches_even_at_rest_but_a_guard_does_not() -> None:
    il = Interlock()
    assert il.observe_at_rest(with_(Permissive.GUARD_CLOSED, "open"), 0.0) is None
    assert il.latched is None
    latched = il.observe_at_rest(with_(Permissive.ESTOP_HEALTHY, "input GPIO23 is inactive"), 5.0)
    assert latched is not None and latched.code is FaultCode.ESTOP_CHAIN_OPEN
    assert latched.cause == "estop_healthy dropped: input GPIO23 is inactive"


def test_fault_codes_have_text_and_stable_numbers() -> None:
    assert FaultCode.GUARD_OPEN == 102 and FaultCode.GUARD_OPEN.text == "the guard is open"
    assert all(code.text for code in FaultCode)
    assert set(FAULT_FOR) == set(INPUT_PERMISSIVES)
