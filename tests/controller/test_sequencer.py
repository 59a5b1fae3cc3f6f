"""The cycle sequencer driven directly: no I/O, no clock, every path through a bag's cycle."""

from __future__ import annotations

import pytest

from edge.controller import sequencer as sq
from edge.errors import CaptureError
from edge.faults import FaultCode
from edge.motion.errors import AxisFault, MotionError, MotionRefused, MotionStopped, MoveRejected
from edge.packml import IllegalMove, MoveKind, State, UnitMode
from edge.results import ReasonCode, ResultStatus
from edge.safety.interlock import Permissive, Reading
from edge.vision.camera.base import CameraError, CameraTimeout

ANGLES = (-60.0, 0.0, 60.0)


def drive(seqr: sq.CycleSequencer, answers: dict[type, sq.Event | None], first: sq.Event) -> list[sq.Command]:
    """Feed ``first``, then answer each command with the scripted event for its type; return all commands."""
    issued: list[sq.Command] = []
    pending = seqr.handle(first)
    while pending:
        cmd = pending.pop(0)
        issued.append(cmd)
        if isinstance(cmd, sq.CycleDone):
            continue
        ans = answers.get(type(cmd))
        if ans is None:
            ans = default_answer(cmd)
        pending.extend(seqr.handle(ans))
    return issued


def default_answer(cmd: sq.Command) -> sq.Event:
    if isinstance(cmd, sq.JournalArrival):
        return sq.ArrivalJournalled(7)
    if isinstance(cmd, sq.CheckPermissives):
        return sq.PermissivesHeld(rig_homed=True)
    if isinstance(cmd, sq.WaitConveyorStopped):
        return sq.ConveyorStopped()
    if isinstance(cmd, sq.Home):
        return sq.Homed()
    if isinstance(cmd, sq.MoveTo):
        return sq.MoveDone(cmd.angle_deg)
    if isinstance(cmd, sq.Capture):
        return sq.CaptureDone(cmd.angle_deg)
    if isinstance(cmd, sq.Park):
        return sq.Parked()
    if isinstance(cmd, sq.Measure):
        return sq.Measured(ResultStatus.OK, ReasonCode.NONE)
    if isinstance(cmd, sq.JournalResult):
        return sq.ResultJournalled(cmd.sequence)
    if isinstance(cmd, sq.Publish):
        return sq.Published(cmd.sequence)
    if isinstance(cmd, sq.WaitAck):
        return sq.Acked(cmd.sequence)
    raise AssertionError(cmd)


def test_a_good_bag_runs_the_whole_cycle_in_order() -> None:
    seqr = sq.CycleSequencer(ANGLES)
    cmds = drive(seqr, {}, sq.BagArrived())
    assert cmds == [
        sq.JournalArrival(), sq.CheckPermissives(), sq.WaitConveyorStopped(),
        sq.MoveTo(-60.0), sq.Capture(-60.0), sq.MoveTo(0.0), sq.Capture(0.0),
        sq.MoveTo(60.0), sq.Capture(60.0),
        sq.Park(), sq.Measure(), sq.JournalResult(7, ResultStatus.OK, ReasonCode.NONE, ""),
        sq.Publish(7), sq.WaitAck(7), sq.CycleDone(7, ResultStatus.OK, ReasonCode.NONE),
    ]  # fmt: skip
    assert seqr.phase is sq.Phase.READY and not seqr.busy
    assert seqr.captured == [-60.0, 0.0, 60.0]


def test_an_unhomed_rig_is_homed_before_the_first_move() -> None:
    seqr = sq.CycleSequencer(ANGLES)
    cmds = drive(seqr, {sq.CheckPermissives: sq.PermissivesHeld(rig_homed=False)}, sq.BagArrived())
    i = cmds.index(sq.Home())
    assert cmds[i - 1] == sq.WaitConveyorStopped() and cmds[i + 1] == sq.MoveTo(-60.0)


def test_a_camera_failure_parks_then_records_failed_without_measuring() -> None:
    seqr = sq.CycleSequencer(ANGLES)
    fail = sq.StepFailed(ReasonCode.CAMERA_TIMEOUT, "no frame", can_park=True)
    cmds = drive(seqr, {sq.Capture: fail}, sq.BagArrived())
    assert sq.Measure() not in cmds
    i = cmds.index(sq.Park())
    assert cmds[i + 1] == sq.JournalResult(7, ResultStatus.FAILED, ReasonCode.CAMERA_TIMEOUT, "no frame")
    assert cmds[-1] == sq.CycleDone(7, ResultStatus.FAILED, ReasonCode.CAMERA_TIMEOUT)


def test_an_interlock_trip_records_failed_without_moving_again() -> None:
    seqr = sq.CycleSequencer(ANGLES)
    trip = sq.StepFailed(ReasonCode.INTERLOCK, "e-stop", can_park=False)
    cmds = drive(seqr, {sq.MoveTo: trip}, sq.BagArrived())
    assert [c for c in cmds if isinstance(c, sq.MoveTo | sq.Park)] == [sq.MoveTo(-60.0)]
    assert cmds[-4:] == [
        sq.JournalResult(7, ResultStatus.FAILED, ReasonCode.INTERLOCK, "e-stop"),
        sq.Publish(7), sq.WaitAck(7), sq.CycleDone(7, ResultStatus.FAILED, ReasonCode.INTERLOCK),
    ]  # fmt: skip


def test_a_failed_park_keeps_the_first_failure_as_the_reason() -> None:
    seqr = sq.CycleSequencer(ANGLES)
    answers: dict[type, sq.Event | None] = {
        sq.Capture: sq.StepFailed(ReasonCode.BAD_CAPTURE, "torn frame"),
        sq.Park: sq.StepFailed(ReasonCode.MOTION_FAULT, "stall", can_park=False),
    }
    cmds = drive(seqr, answers, sq.BagArrived())
    assert sq.JournalResult(7, ResultStatus.FAILED, ReasonCode.BAD_CAPTURE, "torn frame") in cmds


def test_a_rejected_measurement_is_journalled_and_published_like_any_result() -> None:
    seqr = sq.CycleSequencer(ANGLES)
    cmds = drive(
        seqr, {sq.Measure: sq.Measured(ResultStatus.REJECTED, ReasonCode.BAG_PARTIAL, "cut")}, sq.BagArrived()
    )
    assert cmds[-4:] == [
        sq.JournalResult(7, ResultStatus.REJECTED, ReasonCode.BAG_PARTIAL, "cut"),
        sq.Publish(7), sq.WaitAck(7), sq.CycleDone(7, ResultStatus.REJECTED, ReasonCode.BAG_PARTIAL),
    ]  # fmt: skip


def test_an_illegal_event_names_the_event_and_phase_and_changes_nothing() -> None:
    seqr = sq.CycleSequencer(ANGLES)
    with pytest.raises(
        sq.SequencerError, match=r"event Parked is not legal in cycle phase ready \(legal here: BagArrived\)"
    ):
        seqr.handle(sq.Parked())
    assert seqr.phase is sq.Phase.READY
    seqr.handle(sq.BagArrived())
    with pytest.raises(
        sq.SequencerError, match="event BagArrived is not legal in cycle phase journal_arrival"
    ):
        seqr.handle(sq.BagArrived())
    assert seqr.phase is sq.Phase.JOURNAL_ARRIVAL


def test_an_ack_for_another_sequence_is_refused() -> None:
    seqr = sq.CycleSequencer((0.0,))
    pending = seqr.handle(sq.BagArrived())
    while pending:
        cmd = pending.pop(0)
        if isinstance(cmd, sq.WaitAck):
            with pytest.raises(sq.SequencerError, match="ack for sequence 8 while waiting for 7"):
                seqr.handle(sq.Acked(8))
            return
        pending.extend(seqr.handle(default_answer(cmd)))
    raise AssertionError("never waited for the ack")


def test_every_table_rule_has_a_handler_and_no_phase_is_a_dead_end() -> None:
    seqr = sq.CycleSequencer(ANGLES)
    for (_phase, _kind, _guard), (_nxt, rule) in sq.TRANSITIONS.items():
        assert callable(getattr(seqr, f"_rule_{rule}", None)), rule
    sources = {p for (p, _k, _g) in sq.TRANSITIONS}
    assert sources == set(sq.Phase)


def test_no_angles_is_an_error() -> None:
    with pytest.raises(ValueError, match="at least one capture angle"):
        sq.CycleSequencer(())


# --- the shell's decisions, pure -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("exc", "free", "latched"),
    [
        (
            AxisFault("rail", FaultCode.AXIS_DRIVE_FAULT, "drive fault"),
            ReasonCode.MOTION_FAULT,
            ReasonCode.MOTION_FAULT,
        ),
        (MotionRefused("refused", FaultCode.GUARD_OPEN, "guard"), ReasonCode.ABORTED, ReasonCode.INTERLOCK),
        (MotionStopped("stopped"), ReasonCode.ABORTED, ReasonCode.INTERLOCK),
        (MoveRejected("out of range"), ReasonCode.MOTION_FAULT, ReasonCode.MOTION_FAULT),
        (IllegalMove("not in this state"), ReasonCode.MOTION_FAULT, ReasonCode.MOTION_FAULT),
        (MotionError("other"), ReasonCode.MOTION_FAULT, ReasonCode.MOTION_FAULT),
        (CameraTimeout("no frame in 2 s"), ReasonCode.CAMERA_TIMEOUT, ReasonCode.CAMERA_TIMEOUT),
        (CameraError("unplugged"), ReasonCode.BAD_CAPTURE, ReasonCode.BAD_CAPTURE),
        (CaptureError("depth contains NaN"), ReasonCode.BAD_CAPTURE, ReasonCode.BAD_CAPTURE),
    ],
)
def test_one_table_maps_each_step_error_to_its_reason(
    exc: Exception, free: ReasonCode, latched: ReasonCode
) -> None:
    assert sq.failure_reason(exc, latched=False) is free
    assert sq.failure_reason(exc, latched=True) is latched
    assert isinstance(exc, sq.STEP_ERRORS)


def test_step_failed_keeps_the_message_and_refuses_other_errors() -> None:
    ev = sq.step_failed(CameraTimeout("no frame"), latched=False, can_park=True, context="view at -60 deg: ")
    assert ev == sq.StepFailed(ReasonCode.CAMERA_TIMEOUT, "view at -60 deg: no frame", can_park=True)
    with pytest.raises(TypeError, match="KeyError is not a cycle step failure"):
        sq.failure_reason(KeyError("x"), latched=False)


def test_a_bag_is_measured_only_in_execute_in_production() -> None:
    ev = sq.check_permissives(State.IDLE, UnitMode.PRODUCTION, [], rig_homed=True)
    assert ev == sq.StepFailed(
        ReasonCode.ABORTED,
        "bag arrived while the station is in Idle (Production mode); it was not measured",
        can_park=False,
    )
    ev = sq.check_permissives(State.EXECUTE, UnitMode.MAINTENANCE, [], rig_homed=True)
    assert isinstance(ev, sq.StepFailed) and "(Maintenance mode)" in ev.message
    assert sq.check_permissives(
        State.EXECUTE, UnitMode.PRODUCTION, [], rig_homed=False
    ) == sq.PermissivesHeld(rig_homed=False)


def test_permissives_name_what_is_open_except_what_the_cycle_does_itself() -> None:
    later = [(Permissive.CONVEYOR_STOPPED, "running"), (Permissive.RIG_HOMED, "not homed")]
    assert sq.check_permissives(
        State.EXECUTE, UnitMode.PRODUCTION, later, rig_homed=False
    ) == sq.PermissivesHeld(rig_homed=False)
    ev = sq.check_permissives(
        State.EXECUTE, UnitMode.PRODUCTION, [*later, (Permissive.GUARD_CLOSED, "open")], rig_homed=True
    )
    assert ev == sq.StepFailed(
        ReasonCode.INTERLOCK, "interlocks open: guard_closed does not hold (open)", can_park=False
    )


def test_the_conveyor_wait_stops_on_a_stop_a_state_change_or_the_timeout() -> None:
    running = Reading(False, "plc.conveyor_running = 1")
    check = sq.check_conveyor
    assert (
        check(Reading(True, "stopped"), State.EXECUTE, timed_out=True, timeout_s=10) == sq.ConveyorStopped()
    )
    assert check(running, State.EXECUTE, timed_out=False, timeout_s=10) is None
    assert check(running, State.HOLDING, timed_out=False, timeout_s=10) == sq.StepFailed(
        ReasonCode.ABORTED, "station left Execute (Holding)", can_park=False
    )
    assert check(None, State.EXECUTE, timed_out=True, timeout_s=2.5) == sq.StepFailed(
        ReasonCode.INTERLOCK,
        "the PLC did not confirm the conveyor stopped within 2.5 s (no reading)",
        can_park=False,
    )


def test_cycle_moves_need_execute_and_never_run_while_closing() -> None:
    prod, ex = UnitMode.PRODUCTION, State.EXECUTE
    sq.check_cycle_move(prod, ex, MoveKind.CAPTURE, closing=False)
    with pytest.raises(IllegalMove, match="the station is shutting down: no new motion"):
        sq.check_cycle_move(prod, ex, MoveKind.CAPTURE, closing=True)
    with pytest.raises(IllegalMove, match="capture moves need state Execute, the station is in Holding"):
        sq.check_cycle_move(prod, State.HOLDING, MoveKind.CAPTURE, closing=False)
    # homing in a cycle: only what the unit mode allows (Production homes only in Resetting)
    with pytest.raises(
        IllegalMove, match="home moves are not allowed in state Execute in unit mode Production"
    ):
        sq.check_cycle_move(prod, ex, MoveKind.HOME, closing=False)
    sq.check_cycle_move(UnitMode.MAINTENANCE, ex, MoveKind.HOME, closing=False)
