"""One bag's cycle as a pure state machine: events in, commands out, transitions in one table.

The asyncio shell (`edge.controller.station`) executes each command and feeds back the event that
reports how it went; the sequencer does no I/O, no waiting and no logging, so every path through a
cycle (faults included) is tested without sockets or clocks.  The cycle::

    Ready --BagArrived--> Journalling arrival (a sequence number is taken at once, so a bag that
        arrives always ends with exactly one final record, even across a crash)
      -> Checking permissives -> Waiting for the conveyor to stop (confirmed by the PLC)
      -> Homing (only if the rig is not homed) -> for each angle: Moving -> Capturing
      -> Parking -> Measuring -> Journalling the result -> Publishing -> Waiting for the ack -> Ready

A `StepFailed` from any step before Measuring ends the bag as FAILED with its reason: the rig parks
first when it still may move (``can_park``), and the result is journalled and published like any
other, so the PLC always hears about the bag.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum

from edge.errors import EdgeError
from edge.results import ReasonCode, ResultStatus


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
