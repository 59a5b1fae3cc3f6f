"""What the station shows on the buses: journalled results, one at a time, and its status.

`ResultPublisher` feeds journalled results to the pure `Handshake`, which alone decides what is
shown: the oldest unacknowledged result until the PLC acknowledges it, then the next (after a
restart, the unacknowledged ones from before).  The publisher only carries out what it decides: it
puts the shown result on the fieldbus (a result is final in the journal before it is shown) and
records the acknowledgement in the journal.  `to_result` and `bus_status` turn a journal record and
the station's parts into what the buses carry.

An ack is durable before "result valid" drops: the fieldbus holds the bit after the PLC's ack
(`DurableAcks.hold_acks`) until the journal has committed it (`ack_durable`).  So a result is shown
until acked and never after; one whose ack had not reached the journal when the station died is
shown again after the restart under the same sequence, which the PLC takes as a repeat.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace
from datetime import UTC, datetime

from edge.clock import Clock
from edge.controller.errors import StationError
from edge.controller.journal import Journal, Record
from edge.errors import EdgeError
from edge.faults import FaultCode
from edge.fieldbus.base import SEQUENCE_MAX, DurableAcks, Fieldbus, Result, StationStatus
from edge.fieldbus.handshake import Ack, Handshake, Ignored, Publish
from edge.log import get_logger
from edge.motion.rig import Rig
from edge.packml import State, UnitMode
from edge.safety.interlock import Permissive
from edge.safety.supervisor import SafetyStatus

log = get_logger("station")


class ResultPublisher:
    """Shows journalled results on the fieldbus as its `Handshake` decides, oldest unacknowledged first."""

    def __init__(self, journal: Journal, fieldbus: Fieldbus, clock: Clock, retry_s: float = 1.0) -> None:
        self._journal = journal
        self._fieldbus = fieldbus
        self._clock = clock
        self._retry_s = retry_s
        # Every wire sequence but the shown one may wait: the journal, not a queue bound, holds them.
        self._handshake = Handshake(max_queued=SEQUENCE_MAX - 1)
        self._records: dict[int, Record] = {}  # wire sequence -> record, until its ack is journalled
        self._on_bus: Result | None = None  # the handshake's shown result, once the fieldbus has it
        self._wake = asyncio.Event()
        self._acked_waiters: dict[int, asyncio.Future[None]] = {}
        self.republished = 0
        if isinstance(fieldbus, DurableAcks):
            fieldbus.hold_acks()  # result valid drops only once `_journal_ack` has committed the ack

    def __repr__(self) -> str:
        shown = self.shown
        return f"<ResultPublisher shown={shown.sequence if shown else 0} unacknowledged={self.pending}>"

    @property
    def pending(self) -> int:
        """Results published and not yet acknowledged in the journal."""
        return len(self._records)

    @property
    def shown(self) -> Record | None:
        """The record on the fieldbus that waits for its acknowledgement."""
        on_bus = self._on_bus
        if on_bus is None or self._showing() is not on_bus:
            return None
        return self._records[on_bus.sequence]

    async def load(self) -> None:
        """The unacknowledged results from the journal (after a restart): published first, in order."""
        unacked = await self._journal.unacked()
        for rec in unacked:
            self._feed(rec)
        self.republished = len(unacked)
        if unacked:
            log.info("republishing_unacknowledged", count=len(unacked), first=unacked[0].sequence)

    async def enqueue(self, sequence: int) -> None:
        rec = await self._journal.get(sequence)
        if rec is None or not rec.final:
            raise StationError(f"sequence {sequence} is not final in the journal; it cannot be published")
        self._feed(rec)

    def _feed(self, rec: Record) -> None:
        result = to_result(rec)
        self._handshake.handle(Publish(result))
        self._records[result.sequence] = rec
        self._wake.set()

    def ack(self, wire_seq: int) -> None:
        """The PLC acknowledged ``wire_seq``: the handshake decides whether that is the shown result."""
        if self.shown is None:
            log.debug("ack_ignored", wire_sequence=wire_seq, why="no result on the fieldbus waits for one")
            return
        action = self._handshake.handle(Ack(wire_seq))
        if isinstance(action, Ignored):
            log.debug("ack_ignored", wire_sequence=wire_seq, why=action.why)
            return
        self._wake.set()

    def wait_acked(self, sequence: int) -> asyncio.Future[None]:
        fut = self._acked_waiters.get(sequence)
        if fut is None:
            fut = asyncio.get_running_loop().create_future()
            self._acked_waiters[sequence] = fut
        return fut

    async def run(self) -> None:
        while True:
            self._wake.clear()
            await self._journal_ack()
            if not await self._show():
                await self._clock.sleep(self._retry_s)
                continue
            if not self._wake.is_set():
                await self._wake.wait()

    def _showing(self) -> Result | None:
        hs = self._handshake
        return hs.shown if hs.result_valid else None

    async def _journal_ack(self) -> None:
        """Record the acknowledgement of the result on the bus once the handshake has moved past it."""
        on_bus = self._on_bus
        if on_bus is None or self._showing() is on_bus:
            return
        rec = self._records[on_bus.sequence]
        await self._journal.mark_acked(rec.sequence)
        del self._records[on_bus.sequence]
        self._on_bus = None
        log.info("result_acknowledged", sequence=rec.sequence)
        if isinstance(self._fieldbus, DurableAcks):
            try:
                await self._fieldbus.ack_durable(on_bus.sequence)  # committed: now valid may drop
            except EdgeError as exc:
                log.error("ack_durable_not_shown", sequence=rec.sequence, error=str(exc))
        fut = self._acked_waiters.pop(rec.sequence, None)
        if fut is not None and not fut.done():
            fut.set_result(None)

    async def _show(self) -> bool:
        """Put the handshake's shown result on the fieldbus; False if it would not take it."""
        result = self._showing()
        if result is None or result is self._on_bus:
            return True
        rec = self._records[result.sequence]
        # On the bus from the first endpoint that shows it: the PLC can read and ack it on Modbus while
        # the hub still writes it to OPC UA (on its own thread), and that ack must count.
        self._on_bus = result
        try:
            await self._fieldbus.publish_result(result)
        except EdgeError as exc:
            log.error("publish_failed", sequence=rec.sequence, error=str(exc))
            if self._showing() is result:  # not acked where it was shown: show it again later
                self._on_bus = None
                return False
            # acked meanwhile on an endpoint that took it: published, and the ack is journalled next
        await self._journal.mark_published(rec.sequence)
        log.info(
            "result_published",
            sequence=rec.sequence,
            wire_sequence=result.sequence,
            status=result.status.slug,
            queued=len(self._handshake.queued),
        )
        return True


def to_result(rec: Record) -> Result:
    """A final journal record as the buses carry it: its result under its wire sequence."""
    if rec.result is None:
        raise StationError(f"sequence {rec.sequence} is not final in the journal; it cannot be published")
    cycle_ms = rec.result.cycle_time_ms
    result = replace(rec.result, cycle_time_ms=min(cycle_ms, 0xFFFFFFFF)) if cycle_ms else rec.result
    ts = datetime.fromisoformat(rec.finished_at) if rec.finished_at else datetime.now(UTC)
    return Result(rec.wire_sequence, result, ts, rec.tracking_id, rec.clock_synced)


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
        permissives={p.value: p not in missing for p in Permissive},
        rig_homed=rig.homed,
        rig_angle_deg=round(angle, 2) if math.isfinite(angle := rig.rail.position_deg) else 0.0,
    )


__all__ = ["ResultPublisher", "bus_status", "to_result"]
