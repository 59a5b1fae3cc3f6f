"""The interlock rules, pure: permissive readings in, a decision (and a latched fault) out.

These are software permissives on a standard controller, not a safety function (see
docs/safety.md): a hardwired safety relay removes motor power; this logic only watches and refuses.

Rules, all of them here and none elsewhere:

* Motion may start only while every permissive it needs holds (`REQUIRED`; homing alone does not
  need the rig to be homed).  A latched fault is itself a permissive that does not hold.
* If a needed permissive drops during motion, the first one found latches a fault with its code and
  cause; the caller must stop the rig at once.  An open e-stop chain latches even at rest.
* A latched fault stays until an explicit `reset()`, which clears the latch only when the cause is
  gone and never starts motion.  There is no option, mode or command that skips a rule.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum

from edge.errors import MotionRefused
from edge.faults import FaultCode
from edge.packml import MoveKind


class Permissive(Enum):
    """A condition that must hold for the rig to move."""

    ESTOP_HEALTHY = "estop_healthy"
    GUARD_CLOSED = "guard_closed"
    CONVEYOR_STOPPED = "conveyor_stopped"
    RIG_HOMED = "rig_homed"
    PLC_HEARTBEAT_FRESH = "plc_heartbeat_fresh"
    NO_LATCHED_FAULT = "no_latched_fault"


FAULT_FOR: Mapping[Permissive, FaultCode] = {
    Permissive.ESTOP_HEALTHY: FaultCode.ESTOP_CHAIN_OPEN,
    Permissive.GUARD_CLOSED: FaultCode.GUARD_OPEN,
    Permissive.CONVEYOR_STOPPED: FaultCode.CONVEYOR_RUNNING,
    Permissive.RIG_HOMED: FaultCode.RIG_NOT_HOMED,
    Permissive.PLC_HEARTBEAT_FRESH: FaultCode.PLC_HEARTBEAT_STALE,
}
"""The code latched when a permissive drops during motion."""

INPUT_PERMISSIVES: tuple[Permissive, ...] = tuple(
    p for p in Permissive if p is not Permissive.NO_LATCHED_FAULT
)
"""The permissives read from the outside world (the latch is the interlock's own)."""

REQUIRED: Mapping[MoveKind, frozenset[Permissive]] = {
    MoveKind.HOME: frozenset(Permissive) - {Permissive.RIG_HOMED},
    MoveKind.CAPTURE: frozenset(Permissive),
    MoveKind.JOG: frozenset(Permissive),
    MoveKind.CALIBRATE: frozenset(Permissive),
}
"""The permissives each kind of motion needs, at start and throughout."""

LATCH_AT_REST: frozenset[Permissive] = frozenset({Permissive.ESTOP_HEALTHY})
"""Permissives whose drop latches a fault even when nothing moves: an e-stop is always acknowledged."""


@dataclass(frozen=True)
class Reading:
    """One permissive's state and why, in words (e.g. ``input GPIO23 is low``)."""

    holds: bool
    detail: str


Snapshot = Mapping[Permissive, Reading]


@dataclass(frozen=True)
class LatchedFault:
    code: FaultCode
    cause: str
    at_s: float

    def describe(self) -> str:
        return f"fault {int(self.code)} ({self.code.name}): {self.cause}"


class InterlockOpen(MotionRefused):
    """Motion refused: a permissive does not hold (nothing latched by the refusal itself)."""


class InterlockTripped(MotionRefused):
    """A permissive dropped during motion; a fault is now latched."""


class ResetRefused(MotionRefused):
    """The latched fault cannot be reset yet: its cause (or another permissive) still does not hold."""


class Interlock:
    """The interlock state: at most one latched fault.  No I/O; times are passed in."""

    def __init__(self) -> None:
        self._latched: LatchedFault | None = None

    @property
    def latched(self) -> LatchedFault | None:
        return self._latched

    def missing(self, snapshot: Snapshot, kind: MoveKind) -> list[tuple[Permissive, str]]:
        """The permissives ``kind`` needs that do not hold, with why; empty means motion may run."""
        out: list[tuple[Permissive, str]] = []
        for p in INPUT_PERMISSIVES:
            if p not in REQUIRED[kind]:
                continue
            r = snapshot.get(p)
            if r is None:
                out.append((p, "no reading"))
            elif not r.holds:
                out.append((p, r.detail))
        if self._latched is not None:
            out.append((Permissive.NO_LATCHED_FAULT, self._latched.describe()))
        return out

    def check_start(self, snapshot: Snapshot, kind: MoveKind) -> None:
        """Raise `InterlockOpen` unless every permissive ``kind`` needs holds."""
        missing = self.missing(snapshot, kind)
        if missing:
            first, detail = missing[0]
            latched = self._latched if first is Permissive.NO_LATCHED_FAULT else None
            code = latched.code if latched is not None else FAULT_FOR[first]
            raise InterlockOpen(f"{kind.value} motion refused: {_describe(missing)}", code, detail)

    def observe_motion(self, snapshot: Snapshot, kind: MoveKind, now_s: float) -> LatchedFault | None:
        """During motion: latch a fault if a permissive ``kind`` needs dropped; returns the latch."""
        missing = self.missing(snapshot, kind)
        if missing:
            first, detail = missing[0]
            if first is not Permissive.NO_LATCHED_FAULT:
                self.latch(FAULT_FOR[first], f"{first.value} dropped during motion: {detail}", now_s)
        return self._latched

    def check_motion(self, snapshot: Snapshot, kind: MoveKind, now_s: float) -> None:
        """During motion: latch and raise `InterlockTripped` if a needed permissive dropped."""
        latched = self.observe_motion(snapshot, kind, now_s)
        if latched is not None:
            raise InterlockTripped(f"interlock tripped: {latched.describe()}", latched.code, latched.cause)

    def observe_at_rest(self, snapshot: Snapshot, now_s: float) -> LatchedFault | None:
        """At rest: latch a fault for a `LATCH_AT_REST` permissive that does not hold."""
        for p in sorted(LATCH_AT_REST, key=lambda q: q.value):
            r = snapshot.get(p)
            if r is None or not r.holds:
                detail = r.detail if r is not None else "no reading"
                return self.latch(FAULT_FOR[p], f"{p.value} dropped: {detail}", now_s)
        return None

    def latch(self, code: FaultCode, cause: str, now_s: float) -> LatchedFault:
        """Latch a fault; the first one stays (its cause is the one that matters)."""
        if self._latched is None:
            self._latched = LatchedFault(code, cause, now_s)
        return self._latched

    def reset(self, snapshot: Snapshot) -> LatchedFault | None:
        """Clear the latch if every input permissive but rig-homed holds; returns what was cleared.

        The rig may need homing after a fault, and homing needs the latch cleared, so rig-homed is
        the one permissive a reset does not wait for.  Reset changes this object only: it never
        commands motion.
        """
        if self._latched is None:
            return None
        missing = self.missing(snapshot, MoveKind.HOME)
        blocking = [(p, d) for p, d in missing if p is not Permissive.NO_LATCHED_FAULT]
        if blocking:
            first, detail = blocking[0]
            raise ResetRefused(f"reset refused: {_describe(blocking)}", FAULT_FOR[first], detail)
        cleared, self._latched = self._latched, None
        return cleared


def _describe(missing: Sequence[tuple[Permissive, str]]) -> str:
    return "; ".join(f"{p.value} does not hold ({detail})" for p, detail in missing)
