"""One bag's cycle, carried out: the asyncio executor of `edge.controller.sequencer`'s commands.

`CycleRunner` takes arrivals one at a time, feeds the sequencer and executes each command it
returns (journal, motion, views, measurement, publishing), reporting back the event that says how
it went.  What a step's outcome means is decided in the sequencer (`check_permissives`,
`check_conveyor`, `check_cycle_move`, `step_failed`); here are only the waits and the calls.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import structlog

from edge.clock import Clock, hold_time
from edge.controller import sequencer as sq
from edge.controller.arrival_gate import ArrivalGate, Verdict
from edge.controller.config import CycleSection
from edge.controller.disk import JournalFloor
from edge.controller.heap import trim_heap
from edge.controller.journal import Journal, Record
from edge.controller.measure import MeasureError, MeasureWorker, WorkerResult
from edge.controller.publisher import ResultPublisher
from edge.controller.views import ViewCapture
from edge.fieldbus.base import ArrivalCounts
from edge.log import RepeatLimiter, get_logger
from edge.motion.rig import Rig
from edge.packml import MoveKind, PackMLMachine
from edge.results import BagResult, ReasonCode, ResultStatus
from edge.safety.interlock import Permissive
from edge.safety.supervisor import SafetySupervisor
from edge.vision.capture import Capture, CaptureFrame

log = get_logger("station")


class StationObserver(Protocol):
    """Hooks for the simulated plant (fault injection, ground truth); a real station has none."""

    def on_arrival(self, sequence: int, bag: int) -> None: ...

    async def on_step(self, sequence: int, bag: int, command: sq.Command) -> None: ...

    def on_cycle_done(self, sequence: int, bag: int, record: Record, report: CycleReport) -> None: ...


@dataclass
class CycleReport:
    """Where one cycle's time went (real seconds, as measured by the process)."""

    sequence: int
    bag: int
    started_s: float = 0.0  # station clock
    real_start: float = 0.0
    real_total_s: float = 0.0
    waits_s: dict[str, float] = field(default_factory=dict)  # motion, grab, conveyor, ack (real time)
    result: BagResult | None = None  # as the journal finalised it (the one the buses are shown)
    worker_ms: float = 0.0  # the measurement worker's time on the bag, views prepared in motion included
    finish_ms: float = 0.0  # the part of it after the last view
    measure_wall: tuple[float, float] | None = None  # wall-clock span of the measurement (benchmarks)
    timings_ms: dict[str, float] = field(default_factory=dict)  # the pipeline's stages (metrics)
    real_wall_start: float = field(default_factory=time.time)

    @property
    def software_s(self) -> float:
        """Real time spent by the station itself: everything but waiting on motion, camera and PLC."""
        return max(0.0, self.real_total_s - sum(self.waits_s.values()))


def _r(value: float | None, ndigits: int) -> float | None:
    return None if value is None else round(value, ndigits)


def journal_outcome(cmd: sq.JournalResult, measured: BagResult | None, cycle_time_ms: int) -> BagResult:
    """The result the journal finalises for a bag: the sequencer's verdict, with the measured
    dimensions only when it is ok."""
    m = measured if cmd.status is ResultStatus.OK else None
    return BagResult(
        status=cmd.status,
        reason=cmd.reason,
        message=cmd.message,
        length_mm=_r(m.length_mm, 2) if m else None,
        width_mm=_r(m.width_mm, 2) if m else None,
        height_mm=_r(m.height_mm, 2) if m else None,
        volume_l=_r(m.volume_l, 3) if m else None,
        cycle_time_ms=cycle_time_ms,
        capture_id=f"bag-{cmd.sequence:08d}",
        quality=measured.quality if measured is not None else None,  # also a rejection's: which dimension
    )


COUNTER_FOR: dict[ResultStatus, str] = {ResultStatus.OK: "ok", ResultStatus.REJECTED: "rejected"}
"""The counter a finished bag adds to; any other status counts as ``failed``."""


class CycleRunner:
    """Runs each arriving bag through the sequencer, one at a time."""

    def __init__(
        self,
        *,
        cycle: CycleSection,
        park_deg: float,
        state_dir: Path,
        clock: Clock,
        machine: PackMLMachine,
        sequencer: sq.CycleSequencer,
        supervisor: SafetySupervisor,
        rig: Rig,
        views: ViewCapture,
        measurer: MeasureWorker,
        journal: Journal,
        publisher: ResultPublisher,
        observer: StationObserver | None = None,
        floor: JournalFloor | None = None,
    ) -> None:
        self.floor = floor  # checked before each bag: below it the bag is refused (fault 301)
        self.cfg, self.park_deg, self.state_dir = cycle, park_deg, state_dir
        self.clock, self.machine, self.sequencer = clock, machine, sequencer
        self.supervisor, self.rig, self.views = supervisor, rig, views
        self.measurer, self.journal, self.publisher, self.observer = measurer, journal, publisher, observer
        views.timed, views.on_bad_frame = self._wait, self._bad_frame
        self.closing = False  # set by the station on its way out: no new motion
        self.counters = {
            "arrived": 0,
            "ok": 0,
            "rejected": 0,
            "failed": 0,
            "regrabs": 0,
            "arrivals_refused": 0,
            "photo_eye_chatter": 0,
        }
        self.last_result: Record | None = None
        self.reports: list[CycleReport] = []
        self.gate = ArrivalGate(cycle.arrival_debounce_s)
        self.arrivals_taken = 0  # arrivals journalled: what the PLC sees as its trigger's ack
        self._repeats = RepeatLimiter(every_s=10.0)
        self._arrivals: asyncio.Queue[tuple[str, int]] = asyncio.Queue(maxsize=1)  # the gate holds one
        self._frames: list[CaptureFrame] = []
        self._measured: BagResult | None = None  # this bag's measurement, until the journal has it
        self._report: CycleReport | None = None
        self._bag = 0
        self._arrival_s = 0.0
        self._source = ""
        self._tracking_id = 0
        self._trim: asyncio.Future[None] | None = None
        self._steps: dict[type[Any], Callable[[Any], Awaitable[sq.Event]]] = {
            sq.JournalArrival: self._journal_arrival,
            sq.CheckPermissives: self._check_permissives,
            sq.WaitConveyorStopped: self._wait_conveyor,
            sq.Home: self._home,
            sq.MoveTo: self._move_to,
            sq.Capture: self._capture,
            sq.Park: self._park,
            sq.Measure: self._measure,
            sq.JournalResult: self._journal_result,
            sq.Publish: self._publish,
            sq.WaitAck: self._wait_ack,
        }

    def __repr__(self) -> str:
        return f"<CycleRunner bag={self._bag} {self.sequencer!r} queued={self._arrivals.qsize()}>"

    def arrive(self, source: str, tracking_id: int = 0) -> Verdict:
        """A bag arrived (reported by ``source``): taken if the station holds none and the last was
        not just now (`ArrivalGate`), else refused and counted."""
        verdict = self.gate.offer(source, self.clock.now())
        if not verdict.accepted:
            self.counters["arrivals_refused"] = self.gate.refused
            self.counters["photo_eye_chatter"] = self.gate.chatter
            # A trigger storm is one line, then one per 10 s with the count.
            self._repeats.log(
                log,
                "warning",
                "bag_arrival_refused",
                source=source,
                why=verdict.refusal.name.lower(),
                refused=self.gate.refused,
            )
            return verdict
        self._arrivals.put_nowait((source, tracking_id))
        return verdict

    def arrival_counts(self) -> ArrivalCounts:
        g = self.gate
        return ArrivalCounts(self.arrivals_taken, g.refused, g.last_refusal, g.chatter)

    @property
    def idle(self) -> bool:
        """No bag is being cycled or waiting to be."""
        return not self.sequencer.busy and not self.gate.holding

    async def run(self) -> None:
        while True:
            source, tracking_id = await self._arrivals.get()
            try:
                await self.run_cycle(source, tracking_id)
            finally:
                self.gate.release()

    async def run_cycle(self, source: str, tracking_id: int = 0) -> None:
        """One bag from its arrival to its acknowledged result."""
        self._bag += 1
        self._frames, self._measured = [], None
        self._arrival_s = self.clock.now()
        report = CycleReport(0, self._bag, started_s=self._arrival_s, real_start=time.perf_counter())
        self._report = report
        pending: list[sq.Command] = self.sequencer.handle(sq.BagArrived())
        self._source = source
        self._tracking_id = tracking_id
        with structlog.contextvars.bound_contextvars(bag=self._bag):
            while pending:
                cmd = pending.pop(0)
                seq = self.sequencer.sequence or 0
                if self.observer is not None and seq:
                    await self.observer.on_step(seq, self._bag, cmd)
                if isinstance(cmd, sq.CycleDone):
                    self._cycle_done(cmd, report)
                    continue
                event = await self._steps[type(cmd)](cmd)
                pending.extend(self.sequencer.handle(event))

    def _cycle_done(self, cmd: sq.CycleDone, report: CycleReport) -> None:
        self._frames = []  # the views' depth images go before the trim, not at the next arrival
        self._trim = asyncio.ensure_future(asyncio.to_thread(trim_heap))
        report.real_total_s = time.perf_counter() - report.real_start
        key = COUNTER_FOR.get(cmd.status, "failed")
        self.counters[key] += 1
        self.reports.append(report)
        if len(self.reports) > 1000:
            del self.reports[:500]
        rec = self.last_result
        log.info(
            "cycle_done",
            sequence=cmd.sequence,
            status=key,
            reason=cmd.reason.slug,
            cycle_s=round(self.clock.now() - report.started_s, 3),
            software_ms=round(report.software_s * 1000, 1),
        )
        if self.observer is not None and rec is not None:
            self.observer.on_cycle_done(cmd.sequence, report.bag, rec, report)

    def _wait(self, what: str, t0: float) -> None:
        if self._report is not None:
            self._report.waits_s[what] = self._report.waits_s.get(what, 0.0) + time.perf_counter() - t0

    def _bad_frame(self) -> None:
        self.counters["regrabs"] += 1

    def _latched(self) -> bool:
        return self.supervisor.interlock.latched is not None

    # -- the steps, one per sequencer command ---------------------------------------------------------

    async def _journal_arrival(self, cmd: sq.JournalArrival) -> sq.Event:
        seq = await self.journal.record_arrival(self._source, self._tracking_id)
        self.arrivals_taken += 1  # committed: only now does the PLC see its trigger counted
        self.counters["arrived"] += 1
        assert self._report is not None
        self._report.sequence = seq
        structlog.contextvars.bind_contextvars(sequence=seq)
        log.info("bag_arrived", sequence=seq, source=self._source, tracking_id=self._tracking_id)
        if self.observer is not None:
            self.observer.on_arrival(seq, self._bag)
        return sq.ArrivalJournalled(seq)

    async def _check_permissives(self, cmd: sq.CheckPermissives) -> sq.Event:
        if self.floor is not None:
            self.floor.check()  # latches fault 301 below the journal's floor: the bag is refused
        sup = self.supervisor
        missing = sup.interlock.missing(sup.snapshot(), MoveKind.CAPTURE)
        return sq.check_permissives(self.machine.state, self.machine.mode, missing, rig_homed=self.rig.homed)

    async def _wait_conveyor(self, cmd: sq.WaitConveyorStopped) -> sq.Event:
        t0 = time.perf_counter()
        timeout_s = self.cfg.conveyor_stop_timeout_s
        deadline = self.clock.now() + timeout_s
        try:
            while True:
                reading = self.supervisor.snapshot().get(Permissive.CONVEYOR_STOPPED)
                timed_out = self.clock.now() >= deadline
                event = sq.check_conveyor(
                    reading, self.machine.state, timed_out=timed_out, timeout_s=timeout_s
                )
                if event is not None:
                    return event
                await self.clock.sleep(0.05)
        finally:
            self._wait("conveyor", t0)

    async def _home(self, cmd: sq.Home) -> sq.Event:
        # Production allows homing only in Resetting: a rig that lost its home mid-production fails
        # the bag and the station aborts, so the operator's Reset homes it.
        return await self._motion(MoveKind.HOME, self.rig.rail.home, sq.Homed())

    async def _move_to(self, cmd: sq.MoveTo) -> sq.Event:
        return await self._motion(
            MoveKind.CAPTURE,
            lambda: self.rig.rail.move_to(cmd.angle_deg, MoveKind.CAPTURE),
            sq.MoveDone(cmd.angle_deg),
        )

    async def _park(self, cmd: sq.Park) -> sq.Event:
        return await self._motion(
            MoveKind.CAPTURE, lambda: self.rig.rail.move_to(self.park_deg, MoveKind.CAPTURE), sq.Parked()
        )

    async def _motion(self, kind: MoveKind, move: Callable[[], Awaitable[float]], done: sq.Event) -> sq.Event:
        t0 = time.perf_counter()
        try:
            sq.check_cycle_move(self.machine.mode, self.machine.state, kind, closing=self.closing)
            await move()
        except sq.STEP_ERRORS as exc:
            return sq.step_failed(exc, latched=self._latched(), can_park=False)
        finally:
            self._wait("motion", t0)
        return done

    async def _capture(self, cmd: sq.Capture) -> sq.Event:
        got = await self.views.grab_view(cmd.angle_deg, latched=self._latched)
        if isinstance(got, sq.StepFailed):
            return got
        frame, intrinsics = got
        key = f"bag-{self._bag}"
        if not self._frames:
            with hold_time(self.clock):
                await self.measurer.begin(key, self.views.axis_height_m)
        self._frames.append(frame)
        # Its per-view stages run in the worker now, while the rail moves to the next angle.
        self.measurer.add_view(key, len(self._frames) - 1, frame, intrinsics)
        return sq.CaptureDone(cmd.angle_deg)

    async def _measure(self, cmd: sq.Measure) -> sq.Event:
        capture = Capture(
            intrinsics=self.views.intrinsics,
            frames=list(self._frames),
            path=Path(f"bag-{self.sequencer.sequence:08d}"),
        )
        wall0 = time.time()
        try:
            with hold_time(self.clock):
                measured = await self.measurer.finish(f"bag-{self._bag}", capture, self.cfg.measure_timeout_s)
        except MeasureError as exc:
            measured = WorkerResult(ResultStatus.FAILED, ReasonCode.PIPELINE_ERROR, str(exc))
        self._measured = measured  # its dimensions reach the report through the journalled result
        if self._report is not None:
            self._report.worker_ms, self._report.finish_ms = measured.worker_ms, measured.finish_ms
            self._report.timings_ms = dict(measured.timings_ms)
            self._report.measure_wall = (wall0, time.time())
        ok = measured.status is ResultStatus.OK
        # The captures' PNGs are written in a thread, awaited here: on the simulated station virtual
        # time stands still meanwhile, as for the measurement and the journal's commits, so a timeout
        # in virtual seconds does not expire in the disk's real milliseconds.
        with hold_time(self.clock):
            await self.views.retain(capture, self.state_dir, measured_ok=ok, result=measured)
        return sq.Measured(measured.status, measured.reason, measured.message)

    async def _journal_result(self, cmd: sq.JournalResult) -> sq.Event:
        cycle_time_ms = round((self.clock.now() - self._arrival_s) * 1000)
        rec = await self.journal.finalise(cmd.sequence, journal_outcome(cmd, self._measured, cycle_time_ms))
        self.last_result = rec
        if self._report is not None:
            self._report.result = rec.result
        quality = rec.quality.as_json() if rec.quality is not None else {}
        log.info(
            "result_journalled",
            sequence=rec.sequence,
            status=rec.status,
            reason=rec.reason,
            length_mm=rec.length_mm,
            width_mm=rec.width_mm,
            height_mm=rec.height_mm,
            uncertainty_mm=quality.get("uncertainty_mm"),
            evidence=quality.get("evidence"),
            message=rec.message or None,
        )
        return sq.ResultJournalled(cmd.sequence)

    async def _publish(self, cmd: sq.Publish) -> sq.Event:
        await self.publisher.enqueue(cmd.sequence)
        return sq.Published(cmd.sequence)

    async def _wait_ack(self, cmd: sq.WaitAck) -> sq.Event:
        t0 = time.perf_counter()
        await self.publisher.wait_acked(cmd.sequence)
        self._wait("ack", t0)
        return sq.Acked(cmd.sequence)


__all__ = ["CycleReport", "CycleRunner", "StationObserver", "journal_outcome"]
