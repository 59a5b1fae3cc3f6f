"""One bag's cycle as a pure state machine: events in, commands out, transitions in one table.

The asyncio shell (`edge.controller.cycle`, run by `edge.controller.station`) executes each command
and feeds back the event that reports how it went; the sequencer does no I/O, no waiting and no
logging, so every path through a cycle (faults included) is tested without sockets or clocks.  The
cycle::

    Ready --BagArrived--> Journalling arrival (a sequence number is taken at once, so a bag that
        arrives always ends with exactly one final record, even across a crash)
      -> Checking permissives -> Waiting for the conveyor to stop (confirmed by the PLC)
      -> Homing (only if the rig is not homed) -> for each angle: Moving -> Capturing
      -> Parking -> Measuring -> Journalling the result -> Publishing -> Waiting for the ack -> Ready

A `StepFailed` from any step before Measuring ends the bag as FAILED with its reason: the rig parks
first when it still may move (``can_park``), and the result is journalled and published like any
other, so the PLC always hears about the bag.

The shell's own decisions are pure functions here too: `check_permissives` (may this bag be
measured at all), `check_conveyor` (has the PLC confirmed the belt stopped), `check_cycle_move`
(the Execute guard on every cycle move) and `step_failed` with its table `FAILURE_REASONS` (the one
exception -> reason-code mapping).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum

from edge.errors import CaptureError, EdgeError
from edge.motion.errors import AxisFault, MotionError, MotionRefused, MotionStopped, MoveRejected
from edge.packml import IllegalMove, MoveKind, State, UnitMode, check_move
from edge.results import ReasonCode, ResultStatus
from edge.safety.interlock import Permissive, Reading
from edge.vision.camera.base import CameraError, CameraTimeout


class Phase(Enum):
    READY = "ready"
    JOURNAL_ARRIVAL = "journal_arrival"
    CHECK_PERMISSIVES = "check_permissives"
    WAIT_CONVEYOR = "wait_conveyor"
    HOMING = "homing"
    MOVING = "moving"
    CAPTURING = "capturing"
    PARKING = "parking"
    MEASURING = "measuring"
    JOURNAL_RESULT = "journal_result"
    PUBLISHING = "publishing"
    WAIT_ACK = "wait_ack"


# --- events (what the shell reports) ---------------------------------------------------------------


@dataclass(frozen=True)
class BagArrived:
    pass


@dataclass(frozen=True)
class ArrivalJournalled:
    sequence: int


@dataclass(frozen=True)
class PermissivesHeld:
    rig_homed: bool


@dataclass(frozen=True)
class ConveyorStopped:
    pass


@dataclass(frozen=True)
class Homed:
    pass


@dataclass(frozen=True)
class MoveDone:
    angle_deg: float


@dataclass(frozen=True)
class CaptureDone:
    angle_deg: float


@dataclass(frozen=True)
class Parked:
    pass


@dataclass(frozen=True)
class Measured:
    status: ResultStatus
    reason: ReasonCode
    message: str = ""


@dataclass(frozen=True)
class ResultJournalled:
    sequence: int


@dataclass(frozen=True)
class Published:
    sequence: int


@dataclass(frozen=True)
class Acked:
    sequence: int


@dataclass(frozen=True)
class StepFailed:
    """A step before the measurement failed; ``can_park``: the rig may still move (no fault latched)."""

    reason: ReasonCode
    message: str
    can_park: bool = True


Event = (
    BagArrived
    | ArrivalJournalled
    | PermissivesHeld
    | ConveyorStopped
    | Homed
    | MoveDone
    | CaptureDone
    | Parked
    | Measured
    | ResultJournalled
    | Published
    | Acked
    | StepFailed
)

# --- commands (what the shell must do) -------------------------------------------------------------


@dataclass(frozen=True)
class JournalArrival:
    """Take the next sequence number and record the bag as arrived (answer: ArrivalJournalled)."""


@dataclass(frozen=True)
class CheckPermissives:
    """Answer PermissivesHeld, or StepFailed(INTERLOCK) naming what does not hold."""


@dataclass(frozen=True)
class WaitConveyorStopped:
    """Answer ConveyorStopped, or StepFailed(INTERLOCK) after the configured timeout."""


@dataclass(frozen=True)
class Home:
    pass


@dataclass(frozen=True)
class MoveTo:
    angle_deg: float


@dataclass(frozen=True)
class Capture:
    angle_deg: float


@dataclass(frozen=True)
class Park:
    pass


@dataclass(frozen=True)
class Measure:
    pass


@dataclass(frozen=True)
class JournalResult:
    sequence: int
    status: ResultStatus
    reason: ReasonCode
    message: str


@dataclass(frozen=True)
class Publish:
    sequence: int


@dataclass(frozen=True)
class WaitAck:
    sequence: int


@dataclass(frozen=True)
class CycleDone:
    sequence: int
    status: ResultStatus
    reason: ReasonCode


Command = (
    JournalArrival
    | CheckPermissives
    | WaitConveyorStopped
    | Home
    | MoveTo
    | Capture
    | Park
    | Measure
    | JournalResult
    | Publish
    | WaitAck
    | CycleDone
)


class SequencerError(EdgeError, RuntimeError):
    """An event that is not legal in the current phase (a bug in the shell, never plant input)."""


# (phase, event kind, guard) -> (next phase, rule).  Guards: "-" none; "homed"/"unhomed" whether the
# rig is homed; "more"/"last" whether angles remain; "park"/"nopark" whether the rig may still move;
# "captured"/"failed" whether the rig parked after capturing every view or after a failure.
TRANSITIONS: Mapping[tuple[Phase, str, str], tuple[Phase, str]] = {
    (Phase.READY, "BagArrived", "-"): (Phase.JOURNAL_ARRIVAL, "journal_arrival"),
    (Phase.JOURNAL_ARRIVAL, "ArrivalJournalled", "-"): (Phase.CHECK_PERMISSIVES, "check"),
    (Phase.CHECK_PERMISSIVES, "PermissivesHeld", "-"): (Phase.WAIT_CONVEYOR, "wait_conveyor"),
    (Phase.WAIT_CONVEYOR, "ConveyorStopped", "homed"): (Phase.MOVING, "move_first"),
    (Phase.WAIT_CONVEYOR, "ConveyorStopped", "unhomed"): (Phase.HOMING, "home"),
    (Phase.HOMING, "Homed", "-"): (Phase.MOVING, "move_first"),
    (Phase.MOVING, "MoveDone", "-"): (Phase.CAPTURING, "capture"),
    (Phase.CAPTURING, "CaptureDone", "more"): (Phase.MOVING, "move_next"),
    (Phase.CAPTURING, "CaptureDone", "last"): (Phase.PARKING, "park"),
    (Phase.PARKING, "Parked", "captured"): (Phase.MEASURING, "measure"),
    (Phase.PARKING, "Parked", "failed"): (Phase.JOURNAL_RESULT, "journal_failure"),
    (Phase.MEASURING, "Measured", "-"): (Phase.JOURNAL_RESULT, "journal_result"),
    (Phase.JOURNAL_RESULT, "ResultJournalled", "-"): (Phase.PUBLISHING, "publish"),
    (Phase.PUBLISHING, "Published", "-"): (Phase.WAIT_ACK, "wait_ack"),
    (Phase.WAIT_ACK, "Acked", "-"): (Phase.READY, "done"),
    # failures before the measurement: park if the rig may move, then record the failure
    **{
        (p, "StepFailed", "park"): (Phase.PARKING, "fail_and_park")
        for p in (Phase.CHECK_PERMISSIVES, Phase.WAIT_CONVEYOR, Phase.HOMING, Phase.MOVING, Phase.CAPTURING)
    },
    **{
        (p, "StepFailed", "nopark"): (Phase.JOURNAL_RESULT, "fail_no_park")
        for p in (Phase.CHECK_PERMISSIVES, Phase.WAIT_CONVEYOR, Phase.HOMING, Phase.MOVING, Phase.CAPTURING)
    },
    # parking itself failed: the failure (the first one, if any) is recorded without a measurement
    (Phase.PARKING, "StepFailed", "park"): (Phase.JOURNAL_RESULT, "fail_no_park"),
    (Phase.PARKING, "StepFailed", "nopark"): (Phase.JOURNAL_RESULT, "fail_no_park"),
}
"""Every legal step of a cycle; anything else raises `SequencerError`."""


class CycleSequencer:
    """Sequences one bag at a time through `TRANSITIONS` for the configured capture angles."""

    def __init__(self, angles_deg: list[float] | tuple[float, ...]) -> None:
        if not angles_deg:
            raise ValueError("a cycle needs at least one capture angle")
        self.angles_deg = tuple(float(a) for a in angles_deg)
        self.phase = Phase.READY
        self._reset_cycle()

    def _reset_cycle(self) -> None:
        self.sequence: int | None = None
        self.index = 0
        self.rig_homed = False
        self.captured: list[float] = []
        self.failure: StepFailed | None = None
        self.outcome: tuple[ResultStatus, ReasonCode] = (ResultStatus.NONE, ReasonCode.NONE)

    def __repr__(self) -> str:
        return f"<CycleSequencer {self.phase.value} sequence={self.sequence} angle#{self.index}>"

    @property
    def busy(self) -> bool:
        return self.phase is not Phase.READY

    def handle(self, event: Event) -> list[Command]:
        """Take one event; return the commands to execute, in order."""
        kind = type(event).__name__
        guard = self._guard(event)
        entry = TRANSITIONS.get((self.phase, kind, guard))
        if entry is None:
            legal = sorted({k for (p, k, _g) in TRANSITIONS if p is self.phase})
            raise SequencerError(
                f"event {kind} is not legal in cycle phase {self.phase.value} "
                f"(legal here: {', '.join(legal) or 'none'})"
            )
        next_phase, rule = entry
        commands = getattr(self, f"_rule_{rule}")(event)
        self.phase = next_phase
        return commands

    def _guard(self, event: Event) -> str:
        if isinstance(event, ConveyorStopped):
            return "homed" if self.rig_homed else "unhomed"
        if isinstance(event, CaptureDone):
            return "more" if self.index + 1 < len(self.angles_deg) else "last"
        if isinstance(event, StepFailed):
            return "park" if event.can_park else "nopark"
        if isinstance(event, Parked):
            return "failed" if self.failure is not None else "captured"
        return "-"

    # -- rules -----------------------------------------------------------------------------------

    def _rule_journal_arrival(self, event: Event) -> list[Command]:
        self._reset_cycle()
        return [JournalArrival()]

    def _rule_check(self, event: Event) -> list[Command]:
        assert isinstance(event, ArrivalJournalled)
        self.sequence = event.sequence
        return [CheckPermissives()]

    def _rule_wait_conveyor(self, event: Event) -> list[Command]:
        assert isinstance(event, PermissivesHeld)
        self.rig_homed = event.rig_homed
        return [WaitConveyorStopped()]

    def _rule_home(self, event: Event) -> list[Command]:
        return [Home()]

    def _rule_move_first(self, event: Event) -> list[Command]:
        self.index = 0
        return [MoveTo(self.angles_deg[0])]

    def _rule_capture(self, event: Event) -> list[Command]:
        assert isinstance(event, MoveDone)
        return [Capture(self.angles_deg[self.index])]

    def _rule_move_next(self, event: Event) -> list[Command]:
        assert isinstance(event, CaptureDone)
        self.captured.append(event.angle_deg)
        self.index += 1
        return [MoveTo(self.angles_deg[self.index])]

    def _rule_park(self, event: Event) -> list[Command]:
        assert isinstance(event, CaptureDone)
        self.captured.append(event.angle_deg)
        return [Park()]

    def _rule_fail_and_park(self, event: Event) -> list[Command]:
        assert isinstance(event, StepFailed)
        self.failure = event
        return [Park()]

    def _rule_measure(self, event: Event) -> list[Command]:
        return [Measure()]

    def _rule_journal_failure(self, event: Event) -> list[Command]:
        assert self.failure is not None
        return self._journal(ResultStatus.FAILED, self.failure.reason, self.failure.message)

    def _rule_fail_no_park(self, event: Event) -> list[Command]:
        assert isinstance(event, StepFailed)
        first = self.failure or event
        self.failure = first
        return self._journal(ResultStatus.FAILED, first.reason, first.message)

    def _rule_journal_result(self, event: Event) -> list[Command]:
        assert isinstance(event, Measured)
        return self._journal(event.status, event.reason, event.message)

    def _journal(self, status: ResultStatus, reason: ReasonCode, message: str) -> list[Command]:
        assert self.sequence is not None
        self.outcome = (status, reason)
        return [JournalResult(self.sequence, status, reason, message)]

    def _rule_publish(self, event: Event) -> list[Command]:
        assert isinstance(event, ResultJournalled)
        return [Publish(event.sequence)]

    def _rule_wait_ack(self, event: Event) -> list[Command]:
        assert isinstance(event, Published)
        return [WaitAck(event.sequence)]

    def _rule_done(self, event: Event) -> list[Command]:
        assert isinstance(event, Acked) and self.sequence is not None
        if event.sequence != self.sequence:
            raise SequencerError(f"ack for sequence {event.sequence} while waiting for {self.sequence}")
        status, reason = self.outcome
        return [CycleDone(self.sequence, status, reason)]


# --- the shell's decisions -------------------------------------------------------------------------

FAILURE_REASONS: tuple[tuple[type[Exception], ReasonCode, ReasonCode], ...] = (
    # (exception, reason, reason while an interlock fault is latched); the first matching row wins
    (AxisFault, ReasonCode.MOTION_FAULT, ReasonCode.MOTION_FAULT),
    (MotionRefused, ReasonCode.ABORTED, ReasonCode.INTERLOCK),
    (MotionStopped, ReasonCode.ABORTED, ReasonCode.INTERLOCK),
    (MoveRejected, ReasonCode.MOTION_FAULT, ReasonCode.MOTION_FAULT),
    (IllegalMove, ReasonCode.MOTION_FAULT, ReasonCode.MOTION_FAULT),
    (MotionError, ReasonCode.MOTION_FAULT, ReasonCode.MOTION_FAULT),
    (CameraTimeout, ReasonCode.CAMERA_TIMEOUT, ReasonCode.CAMERA_TIMEOUT),
    (CameraError, ReasonCode.BAD_CAPTURE, ReasonCode.BAD_CAPTURE),
    (CaptureError, ReasonCode.BAD_CAPTURE, ReasonCode.BAD_CAPTURE),
)
"""Why a cycle step failed, by the exception it raised: a stop or refusal is the interlock's doing
while a fault is latched, and an abort (Stop, Abort, shutting down) otherwise."""

STEP_ERRORS: tuple[type[Exception], ...] = tuple(row[0] for row in FAILURE_REASONS)
"""The exceptions a cycle step turns into a failed bag; anything else is a bug and ends the run."""


def failure_reason(exc: Exception, *, latched: bool) -> ReasonCode:
    """The reason code for a step that raised ``exc`` (one of `STEP_ERRORS`)."""
    for kind, reason, reason_latched in FAILURE_REASONS:
        if isinstance(exc, kind):
            return reason_latched if latched else reason
    raise TypeError(f"{type(exc).__name__} is not a cycle step failure (see FAILURE_REASONS)")


def step_failed(exc: Exception, *, latched: bool, can_park: bool, context: str = "") -> StepFailed:
    """``exc`` as the `StepFailed` event the sequencer takes (``context`` prefixes the message)."""
    return StepFailed(failure_reason(exc, latched=latched), f"{context}{exc}", can_park=can_park)


def describe_missing(missing: Iterable[tuple[Permissive, str]]) -> str:
    """The permissives that do not hold, as one line (``guard_closed does not hold (open)``)."""
    return "; ".join(f"{p.value} does not hold ({d})" for p, d in missing)


CYCLE_CHECKS_LATER: frozenset[Permissive] = frozenset({Permissive.CONVEYOR_STOPPED, Permissive.RIG_HOMED})
"""Capture permissives the cycle does not require on arrival: it waits for the conveyor to stop and
homes the rig itself."""


def check_permissives(
    state: State, mode: UnitMode, missing: Sequence[tuple[Permissive, str]], *, rig_homed: bool
) -> PermissivesHeld | StepFailed:
    """Answer `CheckPermissives`: measure a bag only in Execute in Production, with the interlocks
    made (``missing``: what the capture motion lacks now)."""
    if state is not State.EXECUTE or mode is not UnitMode.PRODUCTION:
        return StepFailed(
            ReasonCode.ABORTED,
            f"bag arrived while the station is in {state.name.title()} "
            f"({mode.name.title()} mode); it was not measured",
            can_park=False,
        )
    open_now = [(p, d) for p, d in missing if p not in CYCLE_CHECKS_LATER]
    if open_now:
        return StepFailed(
            ReasonCode.INTERLOCK, f"interlocks open: {describe_missing(open_now)}", can_park=False
        )
    return PermissivesHeld(rig_homed=rig_homed)


def check_conveyor(
    reading: Reading | None, state: State, *, timed_out: bool, timeout_s: float
) -> ConveyorStopped | StepFailed | None:
    """One look while waiting for the conveyor: stopped, give up, or ``None`` (keep waiting)."""
    if reading is not None and reading.holds:
        return ConveyorStopped()
    if state is not State.EXECUTE:
        return StepFailed(ReasonCode.ABORTED, f"station left Execute ({state.name.title()})", can_park=False)
    if timed_out:
        detail = reading.detail if reading else "no reading"
        return StepFailed(
            ReasonCode.INTERLOCK,
            f"the PLC did not confirm the conveyor stopped within {timeout_s:g} s ({detail})",
            can_park=False,
        )
    return None


def check_cycle_move(mode: UnitMode, state: State, kind: MoveKind, *, closing: bool) -> None:
    """Raise `IllegalMove` unless a cycle may move the rig now: never while the station shuts down;
    capture moves only in Execute; and whatever the unit mode allows (`edge.packml.check_move`)."""
    if closing:
        raise IllegalMove("the station is shutting down: no new motion")
    if kind is MoveKind.CAPTURE and state is not State.EXECUTE:
        raise IllegalMove(f"capture moves need state Execute, the station is in {state.name.title()}")
    check_move(mode, state, kind)
