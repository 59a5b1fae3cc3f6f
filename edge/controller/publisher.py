"""What the station shows on the buses: journalled results, one at a time, and its status.

`ResultPublisher` shows the oldest unacknowledged journalled result until the PLC acknowledges it,
then the next (after a restart, the unacknowledged ones from before); a result is final in the
journal before it is shown.  `to_result` and `bus_status` turn a journal record and the station's
parts into what the buses carry.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from datetime import UTC, datetime

from edge.clock import Clock
from edge.controller.errors import StationError
from edge.controller.journal import STATUS_BY_NAME, Journal, Record
from edge.errors import EdgeError
from edge.faults import FaultCode
from edge.fieldbus.base import Fieldbus, Result, StationStatus
from edge.log import get_logger
from edge.motion.base import Rig
from edge.packml import State, UnitMode
from edge.results import ReasonCode
from edge.safety.interlock import Permissive
from edge.safety.supervisor import SafetyStatus

log = get_logger("station")


class ResultPublisher:
    """Shows journalled results on the fieldbus one at a time, oldest unacknowledged first."""

    def __init__(self, journal: Journal, fieldbus: Fieldbus, clock: Clock, retry_s: float = 1.0) -> None:
        self._journal = journal
        self._fieldbus = fieldbus
        self._clock = clock
        self._retry_s = retry_s
        self._queue: deque[Record] = deque()
        self._wake = asyncio.Event()
        self._acks: asyncio.Queue[int] = asyncio.Queue()
        self._acked_waiters: dict[int, asyncio.Future[None]] = {}
        self.shown: Record | None = None
        self.republished = 0

    def __repr__(self) -> str:
        return f"<ResultPublisher shown={self.shown.sequence if self.shown else 0} queued={len(self._queue)}>"

    @property
    def pending(self) -> int:
        return len(self._queue)

    async def load(self) -> None:
        """The unacknowledged results from the journal (after a restart): published first, in order."""
        for rec in await self._journal.unacked():
            self._queue.append(rec)
        self.republished = len(self._queue)
        if self._queue:
            log.info("republishing_unacknowledged", count=len(self._queue), first=self._queue[0].sequence)
        self._wake.set()

    async def enqueue(self, sequence: int) -> None:
        rec = await self._journal.get(sequence)
        if rec is None or not rec.final:
            raise StationError(f"sequence {sequence} is not final in the journal; it cannot be published")
        self._queue.append(rec)
        self._wake.set()

    def ack(self, wire_seq: int) -> None:
        self._acks.put_nowait(wire_seq)
        self._wake.set()

    def wait_acked(self, sequence: int) -> asyncio.Future[None]:
        fut = self._acked_waiters.get(sequence)
        if fut is None:
            fut = asyncio.get_running_loop().create_future()
            self._acked_waiters[sequence] = fut
        return fut

    async def run(self) -> None:
        while True:
            await self._drain_acks()
            if self._queue and self.shown is None:
                head = self._queue[0]
                try:
                    await self._fieldbus.publish_result(to_result(head))
                except EdgeError as exc:
                    log.error("publish_failed", sequence=head.sequence, error=str(exc))
                    await self._clock.sleep(self._retry_s)
                    continue
                self.shown = head
                await self._journal.mark_published(head.sequence)
                log.info(
                    "result_published",
                    sequence=head.sequence,
                    wire_sequence=head.wire_sequence,
                    status=head.status,
                    queued=len(self._queue) - 1,
                )
            self._wake.clear()
            if self._acks.empty():
                await self._wake.wait()

    async def _drain_acks(self) -> None:
        while not self._acks.empty():
            wire = self._acks.get_nowait()
            head = self.shown
            if head is None or head.wire_sequence != wire:
                log.debug("ack_ignored", wire_sequence=wire, shown=head.sequence if head else None)
                continue
            await self._journal.mark_acked(head.sequence)
            self._queue.popleft()
            self.shown = None
            log.info("result_acknowledged", sequence=head.sequence)
            fut = self._acked_waiters.pop(head.sequence, None)
            if fut is not None and not fut.done():
                fut.set_result(None)


def to_result(rec: Record) -> Result:
    """A journal record as the buses carry it."""
    status = STATUS_BY_NAME[rec.status or "failed"]
    reason = ReasonCode.from_slug(rec.reason) if rec.reason else ReasonCode.NONE
    ts = datetime.fromisoformat(rec.finished_at) if rec.finished_at else datetime.now(UTC)
    return Result(
        sequence=rec.wire_sequence,
        status=status,
        reason=reason,
        length_mm=rec.length_mm or 0.0,
        width_mm=rec.width_mm or 0.0,
        height_mm=rec.height_mm or 0.0,
        cycle_time_ms=min(int(rec.cycle_time_ms or 0), 0xFFFFFFFF),
        timestamp=ts,
        measured_volume_l=rec.volume_l,
        quality=rec.quality,
    )


def _fault_text(code: FaultCode) -> str:
    return code.text if code is not FaultCode.NONE else ""


def bus_status(
    state: State, mode: UnitMode, sup: SafetyStatus, rig: Rig, *, busy: bool, idle: bool
) -> StationStatus:
    """The status the buses show (``busy``: a bag's cycle runs; ``idle``: none runs or waits)."""
    latched = sup.latched
    missing = {p for p, _ in sup.missing}
    axes_ok = all(a.fault is None for a in rig.axes)
    code = latched.code if latched else FaultCode.NONE
    text = latched.describe() if latched else ""
    return StationStatus(
        state=state,
        unit_mode=mode,
        ready=state is State.EXECUTE and idle,
        busy=busy,
        fault_code=int(code),
        fault_text=text[:200] or _fault_text(code),
        interlocks={
            "estop": Permissive.ESTOP_HEALTHY not in missing,
            "guard": Permissive.GUARD_CLOSED not in missing,
            "motor_ready": axes_ok and latched is None and rig.homed,
        },
        rig_homed=rig.homed,
        rig_angle_deg=round(angle, 2) if math.isfinite(angle := rig.rail.position_deg) else 0.0,
    )


__all__ = ["ResultPublisher", "bus_status", "to_result"]
