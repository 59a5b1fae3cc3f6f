"""The station controller's asyncio shell: it feeds the pure machines and carries out their commands.

Two pure machines decide everything: `edge.packml.PackMLMachine` (the unit's state and mode) and
`edge.controller.sequencer.CycleSequencer` (one bag's cycle).  `Station` only moves events between
them and the plant, in a handful of tasks:

* events: the fieldbus stream (commands, arrivals, acks, the PLC heartbeat into the signal table);
* packml: applies commands in order and runs each acting state's work (Resetting homes the rig,
  Aborting stops and de-energises it, Clearing resets the interlock latch);
* cycle: takes arrivals one at a time and executes the sequencer's commands;
* publisher: shows the oldest unacknowledged journalled result on the buses until the PLC
  acknowledges it, then the next (after a restart, the unacknowledged ones from before);
* status: refreshes the buses' status and turns a latched interlock fault into PackML Abort;
* the safety supervisor's own watch loop.

The maintenance API (`status`, `home`, `jog`, `capture`, `reset`, `set_unit_mode`, `command`) is
what the technician's CLI calls; anything that moves the rig needs unit mode Maintenance and the
interlocks, on top of the rules the axes and the supervisor enforce anyway.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import structlog

from edge.clock import Clock, hold_time
from edge.config import StationConfig
from edge.controller import sequencer as sq
from edge.controller.heap import trim_heap
from edge.controller.journal import STATUS_BY_NAME, Journal, Outcome, Record, wire_sequence
from edge.controller.measure import MeasureError, MeasureOutcome, MeasureWorker
from edge.errors import CaptureError, EdgeError
from edge.faults import FaultCode
from edge.fieldbus.base import (
    BagArrived,
    CommandReceived,
    Fieldbus,
    FieldbusEvent,
    InputChanged,
    PeerHeartbeat,
    PeerSignal,
    Result,
    ResultAcknowledged,
    StationStatus,
)
from edge.log import get_logger
from edge.maintenance.control import ControlServer
from edge.motion.base import Rig
from edge.motion.errors import AxisFault, MotionError, MotionRefused, MotionStopped, MoveRejected
from edge.packml import (
    ACTING_STATES,
    Command,
    IllegalCommand,
    IllegalModeChange,
    IllegalMove,
    MoveKind,
    PackMLMachine,
    State,
    UnitMode,
    check_move,
)
from edge.results import ReasonCode, ResultStatus
from edge.safety.config import HeartbeatSource, SignalSource
from edge.safety.interlock import Permissive
from edge.safety.signals import SignalTable
from edge.safety.supervisor import SafetySupervisor
from edge.vision.camera.base import CameraError, CameraTimeout, DepthCamera
from edge.vision.capture import Capture, CaptureFrame, write_capture
from edge.vision.frames import validate_frame
from edge.vision.pipeline import rail_axis_height_m
from edge.vision.pose import rig_camera_to_world

log = get_logger("station")


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def catch_stop_signals(loop: asyncio.AbstractEventLoop, handler: Callable[[], None]) -> None:
    """SIGINT/SIGTERM call ``handler`` on the loop (where signals can be handled at all)."""
    for sig in STOP_SIGNALS:
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, handler)


def release_stop_signals(loop: asyncio.AbstractEventLoop) -> None:
    for sig in STOP_SIGNALS:
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.remove_signal_handler(sig)


class StationError(EdgeError, RuntimeError):
    """A maintenance request the station refuses (wrong mode, interlocks open, busy)."""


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
    measure: MeasureOutcome | None = None
    measure_wall: tuple[float, float] | None = None  # wall-clock span of the measurement (benchmarks)
    real_wall_start: float = field(default_factory=time.time)

    @property
    def software_s(self) -> float:
        """Real time spent by the station itself: everything but waiting on motion, camera and PLC."""
        return max(0.0, self.real_total_s - sum(self.waits_s.values()))


def _fault_text(code: FaultCode) -> str:
    return code.text if code is not FaultCode.NONE else ""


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


class Station:
    """The running station (see the module docstring)."""

    def __init__(
        self,
        cfg: StationConfig,
        *,
        clock: Clock,
        fieldbus: Fieldbus,
        rig: Rig,
        supervisor: SafetySupervisor,
        signals: SignalTable,
        camera: DepthCamera,
        journal: Journal,
        measurer: MeasureWorker,
        observer: StationObserver | None = None,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.fieldbus = fieldbus
        self.rig = rig
        self.supervisor = supervisor
        self.signals = signals
        self.camera = camera
        self.journal = journal
        self.measurer = measurer
        self.observer = observer
        self.machine = PackMLMachine()
        self.sequencer = sq.CycleSequencer(cfg.rig.angles_deg)
        self.publisher = ResultPublisher(journal, fieldbus, clock)
        self._arrivals: asyncio.Queue[str] = asyncio.Queue()
        self._commands: asyncio.Queue[tuple[Command, str]] = asyncio.Queue()
        self._tasks: list[asyncio.Task[Any]] = []
        self._acting: asyncio.Task[None] | None = None
        self._frames: list[CaptureFrame] = []
        self._report: CycleReport | None = None
        self._bag = 0
        self._arrival_s = 0.0
        self._last_status: StationStatus | None = None
        self._maintenance_busy = False
        self.counters = {"arrived": 0, "ok": 0, "rejected": 0, "failed": 0, "regrabs": 0}
        self.last_result: Record | None = None
        self.reports: list[CycleReport] = []
        self.recovered: list[int] = []
        self._closing = False
        self._control: ControlServer | None = None
        self._failure: BaseException | None = None
        self.failed = asyncio.Event()
        self._trip_task: asyncio.Future[None] | None = None
        self._trim: asyncio.Future[None] | None = None
        self._hb_signal = self._heartbeat_signal()
        self._axis_height_m = self._nominal_axis_height_m()

    def __repr__(self) -> str:
        return f"<Station {self.machine.state.name} {self.sequencer!r}>"

    def _heartbeat_signal(self) -> str | None:
        src = self.cfg.safety.plc_heartbeat_fresh
        return src.signal if isinstance(src, HeartbeatSource | SignalSource) else None

    # -- life cycle -------------------------------------------------------------------------------

    async def start(self) -> None:
        """Open the journal (recovering an interrupted run) and start every task."""
        self.recovered = await self.journal.open()
        if self.recovered:
            log.warning(
                "journal_recovered",
                sequences=self.recovered,
                why="the station stopped during these bags' cycles; recorded as failed/aborted",
            )
        await self.publisher.load()
        await self.measurer.start()
        spawn = self._spawn
        spawn(self.supervisor.run(), "supervisor")
        spawn(self._events(), "events")
        spawn(self._packml(), "packml")
        spawn(self.publisher.run(), "publisher")
        spawn(self._cycles(), "cycle")
        spawn(self._status_loop(), "status")
        await self._open_control_channel()
        log.info(
            "station_started",
            state=self.machine.state.name,
            angles_deg=list(self.sequencer.angles_deg),
            last_sequence=self.journal.db.last_sequence(),
            unacknowledged=self.publisher.pending,
        )

    def _spawn(self, coro: Awaitable[Any], name: str) -> None:
        task = asyncio.ensure_future(coro)
        task.set_name(f"station {name}")
        task.add_done_callback(self._task_done)
        self._tasks.append(task)

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        if task.cancelled() or self._closing:
            return
        exc = task.exception()
        if exc is not None and self._failure is None:
            # A task that dies is a bug or a journal that cannot be written: stop the rig, end the run.
            self._failure = exc
            self.failed.set()
            log.critical("station_task_failed", task=task.get_name(), error=f"{type(exc).__name__}: {exc}")
            self._trip_task = asyncio.ensure_future(self._trip_rig("station task failed"))

    @property
    def failure(self) -> BaseException | None:
        return self._failure

    async def _open_control_channel(self) -> None:
        """Serve the technician's CLI on the local socket; a station that cannot still measures bags."""
        from edge.controller.control import StationControl

        server = ControlServer.from_config(StationControl(self), self.cfg.control, self.cfg.station.state_dir)
        try:
            await server.start()
        except (OSError, EdgeError) as exc:
            log.error("control_channel_unavailable", path=str(server.path), error=str(exc))
            return
        self._control = server

    async def aclose(self, grace_s: float = 3.0) -> None:
        """Stop safely: halt and de-energise the rig, let the cycle record its bag, flush the journal."""
        if self._closing:
            return
        self._closing = True
        log.info("station_stopping", phase=self.sequencer.phase.value)
        if self._control is not None:
            await self._control.aclose()
            self._control = None
        await self._trip_rig("station shutting down")
        if self.sequencer.busy:
            # The stopped move (or the measurement under way) ends the bag; give it a moment to
            # journal its final record, so the bag is not left for the next start to recover.
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._until_recorded(), grace_s)
        for t in self._tasks:
            t.cancel()
        if self._acting is not None:
            self._acting.cancel()
        await asyncio.gather(*self._tasks, *([self._acting] if self._acting else []), return_exceptions=True)
        self._tasks.clear()
        try:
            await self.rig.aclose()
        finally:
            self.supervisor.close()
            await self.measurer.aclose()
            await self.camera.aclose()
            await self.journal.aclose()
            log.info("station_stopped")

    async def _until_recorded(self) -> None:
        while self.sequencer.phase not in (sq.Phase.READY, sq.Phase.PUBLISHING, sq.Phase.WAIT_ACK):
            await asyncio.sleep(0.01)

    async def _trip_rig(self, why: str) -> None:
        for axis in self.rig.axes:
            try:
                await axis.trip(FaultCode.NONE, why)
            except Exception as exc:  # every axis gets its stop even if one fails
                log.error("rig_stop_failed", axis=axis.name, error=str(exc))

    # -- events in ---------------------------------------------------------------------------------

    async def _events(self) -> None:
        async for event in self.fieldbus.events():
            self.handle_event(event)

    def handle_event(self, event: FieldbusEvent) -> None:
        if isinstance(event, PeerHeartbeat):
            if self._hb_signal is not None:
                self.signals.set(self._hb_signal, event.value, self.clock.now())
        elif isinstance(event, ResultAcknowledged):
            self.publisher.ack(event.sequence)
        elif isinstance(event, BagArrived):
            log.info("bag_arrival_reported", source=event.source)
            self._arrivals.put_nowait(event.source)
        elif isinstance(event, CommandReceived):
            self._commands.put_nowait((event.command, event.source))
        elif isinstance(event, PeerSignal):
            # e.g. the PLC's conveyor_running register -> signal plc.conveyor_running ([safety]).
            self.signals.set(f"plc.{event.name}", bool(event.value), self.clock.now())
        elif isinstance(event, InputChanged):
            log.debug("input_changed", input=event.name, active=event.active)

    # -- PackML ------------------------------------------------------------------------------------

    async def _packml(self) -> None:
        while True:
            cmd, source = await self._commands.get()
            self._apply(cmd, source)

    def _apply(self, cmd: Command, source: str) -> bool:
        before = self.machine.state
        try:
            tr = self.machine.command(cmd)
        except IllegalCommand as exc:
            log.warning("command_refused", command=cmd.name, source=source, reason=str(exc))
            return False
        log.info("packml_state", state=tr.target.name, previous=before.name, command=cmd.name, source=source)
        self._enter(tr.target)
        return True

    def _enter(self, state: State) -> None:
        if state not in ACTING_STATES or state is State.EXECUTE:
            return
        work: dict[State, Callable[[], Awaitable[bool]]] = {
            State.RESETTING: self._resetting,
            State.STARTING: self._nothing,
            State.STOPPING: self._stopping,
            State.ABORTING: self._aborting,
            State.CLEARING: self._clearing,
            State.HOLDING: self._until_cycle_idle,
            State.SUSPENDING: self._until_cycle_idle,
            State.UNHOLDING: self._nothing,
            State.UNSUSPENDING: self._nothing,
            State.COMPLETING: self._until_cycle_idle,
        }
        previous = self._acting
        self._acting = asyncio.ensure_future(self._act(state, work[state], previous))
        self._acting.set_name(f"packml {state.name.lower()}")

    async def _act(
        self, state: State, work: Callable[[], Awaitable[bool]], previous: asyncio.Task[None] | None
    ) -> None:
        if previous is not None and not previous.done():
            previous.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await previous
        try:
            done = await work()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.error("packml_work_failed", state=state.name, error=f"{type(exc).__name__}: {exc}")
            done = False
        if self.machine.state is not state:
            return
        if done:
            tr = self.machine.state_complete()
            log.info("packml_state", state=tr.target.name, previous=state.name, command="StateComplete")
            self._enter(tr.target)
        elif state is not State.ABORTING:
            self._apply(Command.ABORT, "station")

    async def _nothing(self) -> bool:
        return True

    async def _resetting(self) -> bool:
        """Reset: clear the latch (refused while its cause is present), then home the rig."""
        try:
            await self.supervisor.reset()
        except MotionRefused as exc:
            log.warning("reset_refused", reason=str(exc))
            return False
        check_move(self.machine.mode, self.machine.state, MoveKind.HOME)
        log.info("homing_for_reset")
        await self.rig.rail.home()
        if self.rig.lift is not None:
            await self.rig.lift.home()
        return True

    async def _stopping(self) -> bool:
        await self.rig.stop()
        await self._until_cycle_idle()
        return True

    async def _aborting(self) -> bool:
        await self._trip_rig("PackML Abort")
        return True

    async def _clearing(self) -> bool:
        try:
            await self.supervisor.reset()
        except MotionRefused as exc:
            log.warning("clear_refused", reason=str(exc))
            return False
        return True

    async def _until_cycle_idle(self) -> bool:
        while self.sequencer.busy:
            await self.clock.sleep(0.05)
        return True

    # -- status ------------------------------------------------------------------------------------

    def station_status(self) -> StationStatus:
        sup = self.supervisor.status()
        latched = sup.latched
        missing = {p for p, _ in sup.missing}
        axes_ok = all(a.fault is None for a in self.rig.axes)
        code = latched.code if latched else FaultCode.NONE
        text = latched.describe() if latched else ""
        return StationStatus(
            state=self.machine.state,
            unit_mode=self.machine.mode,
            ready=self.machine.state is State.EXECUTE and not self.sequencer.busy and self._arrivals.empty(),
            busy=self.sequencer.busy,
            fault_code=int(code),
            fault_text=text[:200] or _fault_text(code),
            interlocks={
                "estop": Permissive.ESTOP_HEALTHY not in missing,
                "guard": Permissive.GUARD_CLOSED not in missing,
                "motor_ready": axes_ok and latched is None and self.rig.homed,
            },
            rig_homed=self.rig.homed,
            rig_angle_deg=round(angle, 2) if math.isfinite(angle := self.rig.rail.position_deg) else 0.0,
        )

    async def _status_loop(self) -> None:
        while True:
            latched = self.supervisor.interlock.latched
            if latched is not None and self.machine.state not in (
                State.ABORTING,
                State.ABORTED,
                State.CLEARING,
            ):
                log.error(
                    "abort_on_fault", code=int(latched.code), fault=latched.code.name, cause=latched.cause
                )
                self._apply(Command.ABORT, "interlock")
            status = self.station_status()
            if status != self._last_status:
                await self.fieldbus.set_status(status)
                self._last_status = status
            await self.clock.sleep(self.cfg.cycle.status_period_s)

    # -- the cycle ---------------------------------------------------------------------------------

    async def _cycles(self) -> None:
        while True:
            source = await self._arrivals.get()
            await self._run_cycle(source)

    async def _run_cycle(self, source: str) -> None:
        self._bag += 1
        self._frames = []
        self._arrival_s = self.clock.now()
        report = CycleReport(0, self._bag, started_s=self._arrival_s, real_start=time.perf_counter())
        self._report = report
        pending: list[sq.Command] = self.sequencer.handle(sq.BagArrived())
        self._source = source
        with structlog.contextvars.bound_contextvars(bag=self._bag):
            while pending:
                cmd = pending.pop(0)
                seq = self.sequencer.sequence or 0
                if self.observer is not None and seq:
                    await self.observer.on_step(seq, self._bag, cmd)
                if isinstance(cmd, sq.CycleDone):
                    self._cycle_done(cmd, report)
                    continue
                event = await self._execute(cmd)
                pending.extend(self.sequencer.handle(event))

    def _cycle_done(self, cmd: sq.CycleDone, report: CycleReport) -> None:
        self._trim = asyncio.ensure_future(asyncio.to_thread(trim_heap))
        report.real_total_s = time.perf_counter() - report.real_start
        key = {ResultStatus.OK: "ok", ResultStatus.REJECTED: "rejected"}.get(cmd.status, "failed")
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

    async def _execute(self, cmd: sq.Command) -> sq.Event:
        if isinstance(cmd, sq.JournalArrival):
            seq = await self.journal.record_arrival(self._source)
            self.counters["arrived"] += 1
            assert self._report is not None
            self._report.sequence = seq
            structlog.contextvars.bind_contextvars(sequence=seq)
            log.info("bag_arrived", sequence=seq, source=self._source)
            if self.observer is not None:
                self.observer.on_arrival(seq, self._bag)
            return sq.ArrivalJournalled(seq)
        if isinstance(cmd, sq.CheckPermissives):
            return self._check_permissives()
        if isinstance(cmd, sq.WaitConveyorStopped):
            return await self._wait_conveyor()
        if isinstance(cmd, sq.Home):
            return await self._motion(self._home_in_cycle, sq.Homed())
        if isinstance(cmd, sq.MoveTo):
            return await self._motion(lambda: self._capture_move(cmd.angle_deg), sq.MoveDone(cmd.angle_deg))
        if isinstance(cmd, sq.Capture):
            return await self._capture(cmd.angle_deg)
        if isinstance(cmd, sq.Park):
            return await self._motion(lambda: self._capture_move(self.cfg.motion.rail.park_deg), sq.Parked())
        if isinstance(cmd, sq.Measure):
            return await self._measure()
        if isinstance(cmd, sq.JournalResult):
            return await self._journal_result(cmd)
        if isinstance(cmd, sq.Publish):
            await self.publisher.enqueue(cmd.sequence)
            return sq.Published(cmd.sequence)
        if isinstance(cmd, sq.WaitAck):
            t0 = time.perf_counter()
            await self.publisher.wait_acked(cmd.sequence)
            self._wait("ack", t0)
            return sq.Acked(cmd.sequence)
        raise AssertionError(f"unhandled cycle command {cmd!r}")

    def _check_permissives(self) -> sq.Event:
        state = self.machine.state
        if state is not State.EXECUTE or self.machine.mode is not UnitMode.PRODUCTION:
            return sq.StepFailed(
                ReasonCode.ABORTED,
                f"bag arrived while the station is in {state.name.title()} "
                f"({self.machine.mode.name.title()} mode); it was not measured",
                can_park=False,
            )
        missing = [
            (p, d)
            for p, d in self.supervisor.interlock.missing(self.supervisor.snapshot(), MoveKind.CAPTURE)
            if p not in (Permissive.CONVEYOR_STOPPED, Permissive.RIG_HOMED)
        ]
        if missing:
            text = "; ".join(f"{p.value} does not hold ({d})" for p, d in missing)
            return sq.StepFailed(ReasonCode.INTERLOCK, f"interlocks open: {text}", can_park=False)
        return sq.PermissivesHeld(rig_homed=self.rig.homed)

    async def _wait_conveyor(self) -> sq.Event:
        t0 = time.perf_counter()
        deadline = self.clock.now() + self.cfg.cycle.conveyor_stop_timeout_s
        try:
            while True:
                reading = self.supervisor.snapshot().get(Permissive.CONVEYOR_STOPPED)
                if reading is not None and reading.holds:
                    return sq.ConveyorStopped()
                if self.machine.state is not State.EXECUTE:
                    return sq.StepFailed(
                        ReasonCode.ABORTED,
                        f"station left Execute ({self.machine.state.name.title()})",
                        can_park=False,
                    )
                if self.clock.now() >= deadline:
                    detail = reading.detail if reading else "no reading"
                    return sq.StepFailed(
                        ReasonCode.INTERLOCK,
                        f"the PLC did not confirm the conveyor stopped within "
                        f"{self.cfg.cycle.conveyor_stop_timeout_s:g} s ({detail})",
                        can_park=False,
                    )
                await self.clock.sleep(0.05)
        finally:
            self._wait("conveyor", t0)

    async def _home_in_cycle(self) -> None:
        if self._closing:
            raise IllegalMove("the station is shutting down: no new motion")
        # Production allows homing only in Resetting: a rig that lost its home mid-production fails
        # the bag and the station aborts, so the operator's Reset homes it.
        check_move(self.machine.mode, self.machine.state, MoveKind.HOME)
        await self.rig.rail.home()

    async def _capture_move(self, angle_deg: float) -> None:
        if self._closing:
            raise IllegalMove("the station is shutting down: no new motion")
        if self.machine.state is not State.EXECUTE:
            raise IllegalMove(
                f"capture moves need state Execute, the station is in {self.machine.state.name.title()}"
            )
        check_move(self.machine.mode, self.machine.state, MoveKind.CAPTURE)
        await self.rig.rail.move_to(angle_deg, MoveKind.CAPTURE)

    async def _motion(self, move: Callable[[], Awaitable[None]], done: sq.Event) -> sq.Event:
        t0 = time.perf_counter()
        try:
            await move()
        except AxisFault as exc:
            return sq.StepFailed(ReasonCode.MOTION_FAULT, str(exc), can_park=False)
        except (MotionRefused, MotionStopped) as exc:
            return sq.StepFailed(
                ReasonCode.INTERLOCK if self.supervisor.interlock.latched else ReasonCode.ABORTED,
                str(exc),
                can_park=False,
            )
        except (MoveRejected, IllegalMove, MotionError) as exc:
            return sq.StepFailed(ReasonCode.MOTION_FAULT, str(exc), can_park=False)
        finally:
            self._wait("motion", t0)
        return done

    @property
    def _bag_key(self) -> str:
        return f"bag-{self._bag}"

    def _nominal_axis_height_m(self) -> float:
        """The rail axis height the views are levelled about, from the rig's poses at the configured
        angles (what `measure_capture` finds from the recorded poses of the same capture)."""
        rig = self.cfg.rig
        poses = [
            rig_camera_to_world(a + rig.offset_for(a), rig.radius_m, rig.axis_height_m)
            for a in rig.angles_deg
        ]
        return rail_axis_height_m(poses, rig.axis_height_m)

    def _pose_now(self, nominal_deg: float) -> Any:
        """The recorded pose: the rail's settled encoder angle plus its calibrated offset."""
        rig = self.cfg.rig
        angle = self.rig.rail.position_deg + rig.offset_for(nominal_deg)
        return rig_camera_to_world(angle, rig.radius_m, rig.axis_height_m)

    async def _capture(self, angle_deg: float) -> sq.Event:
        cyc = self.cfg.cycle
        last: str = ""
        reason = ReasonCode.CAMERA_TIMEOUT
        for attempt in range(cyc.capture_retries + 1):
            if not self.rig.rail.ready_for_capture:
                return sq.StepFailed(
                    ReasonCode.MOTION_FAULT,
                    f"rail not in position for the {angle_deg:g} deg view",
                    can_park=self.supervisor.interlock.latched is None,
                )
            t0 = time.perf_counter()
            try:
                img = await self.camera.grab(cyc.capture_average, cyc.camera_timeout_s)
            except CameraTimeout as exc:
                last, reason = str(exc), ReasonCode.CAMERA_TIMEOUT
                log.warning("capture_timeout", angle_deg=angle_deg, attempt=attempt + 1, error=last)
                continue
            except CameraError as exc:
                last, reason = str(exc), ReasonCode.BAD_CAPTURE
                log.warning("capture_failed", angle_deg=angle_deg, attempt=attempt + 1, error=last)
                continue
            finally:
                self._wait("grab", t0)
            name = f"depth_{angle_deg:+.0f}.png".replace("+", "")
            frame = CaptureFrame(
                angle_deg=angle_deg,
                depth_m=img.depth_m,
                camera_to_world=self._pose_now(angle_deg),
                timestamp=img.timestamp,
                name=name,
            )
            try:
                validate_frame(frame, img.intrinsics)
            except CaptureError as exc:
                last, reason = str(exc), ReasonCode.BAD_CAPTURE
                self.counters["regrabs"] += 1
                log.warning("bad_frame", angle_deg=angle_deg, attempt=attempt + 1, error=last)
                continue
            if not self._frames:
                await self.measurer.begin(self._bag_key, self._axis_height_m)
            self._frames.append(frame)
            # Its per-view stages run in the worker now, while the rail moves to the next angle.
            self.measurer.add_view(self._bag_key, len(self._frames) - 1, frame, img.intrinsics)
            return sq.CaptureDone(angle_deg)
        return sq.StepFailed(reason, f"view at {angle_deg:g} deg: {last}", can_park=True)

    async def _measure(self) -> sq.Event:
        capture = Capture(
            intrinsics=self.camera.intrinsics,
            frames=list(self._frames),
            path=Path(f"bag-{self.sequencer.sequence:08d}"),
        )
        self._capture_obj = capture
        wall0 = time.time()
        try:
            with hold_time(self.clock):
                outcome = await self.measurer.finish(self._bag_key, capture, self.cfg.cycle.measure_timeout_s)
        except MeasureError as exc:
            outcome = MeasureOutcome(ResultStatus.FAILED, ReasonCode.PIPELINE_ERROR, str(exc))
        if self._report is not None:
            self._report.measure = outcome
            self._report.measure_wall = (wall0, time.time())
        state = Path(self.cfg.station.state_dir)
        await self._keep_capture(capture, state / "captures", self.cfg.cycle.keep_captures)
        if outcome.status is not ResultStatus.OK:
            await self._keep_capture(
                capture, state / "captures-rejected", self.cfg.cycle.keep_rejected_captures
            )
        return sq.Measured(outcome.status, outcome.reason, outcome.message)

    async def _keep_capture(self, capture: Capture, root: Path, keep: int) -> None:
        """Write ``capture`` under ``root`` and delete all but the newest ``keep`` there."""
        if keep <= 0:
            return
        assert capture.path is not None
        try:
            await asyncio.to_thread(write_capture, root / capture.path.name, capture)
            old = sorted(p for p in root.iterdir() if p.is_dir())[:-keep]
            for p in old:
                await asyncio.to_thread(_rmtree, p)
        except OSError as exc:  # a full disk must not cost the result
            log.warning("capture_not_kept", directory=str(root), error=str(exc))

    async def _journal_result(self, cmd: sq.JournalResult) -> sq.Event:
        m = self._report.measure if self._report is not None else None
        ok = cmd.status is ResultStatus.OK and m is not None
        outcome = Outcome(
            status=cmd.status,
            reason=cmd.reason,
            message=cmd.message,
            length_mm=round(m.length_mm, 2) if ok and m and m.length_mm is not None else None,
            width_mm=round(m.width_mm, 2) if ok and m and m.width_mm is not None else None,
            height_mm=round(m.height_mm, 2) if ok and m and m.height_mm is not None else None,
            volume_l=round(m.volume_l, 3) if ok and m and m.volume_l is not None else None,
            cycle_time_ms=round((self.clock.now() - self._arrival_s) * 1000),
            capture_id=f"bag-{cmd.sequence:08d}",
            quality=m.quality if m is not None else None,  # also a rejection's: which dimension failed
        )
        rec = await self.journal.finalise(cmd.sequence, outcome)
        self.last_result = rec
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

    # -- maintenance API (issue 7's CLI) -------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """Everything a technician asks first, as plain data."""
        sup = self.supervisor.status()
        last = self.last_result
        return {
            "state": self.machine.state.name.title(),
            "state_number": int(self.machine.state),
            "unit_mode": self.machine.mode.name.title(),
            "unit_mode_number": int(self.machine.mode),
            "cycle_phase": self.sequencer.phase.value,
            "interlocks": {p.value: p not in {q for q, _ in sup.missing} for p in Permissive},
            "interlocks_missing": {p.value: d for p, d in sup.missing},
            "fault": None
            if sup.latched is None
            else {
                "code": int(sup.latched.code),
                "name": sup.latched.code.name,
                "cause": sup.latched.cause,
            },
            "rig": {
                "angle_deg": self.rig.rail.position_deg,
                "homed": self.rig.homed,
                "state": self.rig.rail.state.value,
            },
            "last_result": None if last is None else last.as_json(),
            "counters": dict(self.counters),
            "unacknowledged": self.publisher.pending,
        }

    async def command(self, cmd: Command | int, source: str = "cli") -> bool:
        """A PackML command, as the PLC or SCADA would send it; returns whether it was legal."""
        return self._apply(Command(cmd), source)

    def set_unit_mode(self, mode: UnitMode | int | str) -> None:
        """Change the unit mode (only in Stopped, Idle or Aborted); raises `StationError` otherwise."""
        if isinstance(mode, str):
            try:
                mode = UnitMode[mode.upper()]
            except KeyError:
                raise StationError(
                    f"unit mode {mode!r} is not one of production, maintenance, manual"
                ) from None
        before = self.machine.mode
        try:
            self.machine.set_mode(mode)
        except IllegalModeChange as exc:
            raise StationError(str(exc)) from None
        log.info("unit_mode", mode=self.machine.mode.name, previous=before.name)

    async def reset(self) -> str | None:
        """The explicit fault reset (never moves); returns the fault it cleared, if any."""
        try:
            cleared = await self.supervisor.reset()
        except MotionRefused as exc:
            raise StationError(str(exc)) from None
        return None if cleared is None else cleared.describe()

    def _require_maintenance(self, kind: MoveKind) -> None:
        if self.machine.mode is not UnitMode.MAINTENANCE:
            raise StationError(
                f"{kind.value} needs unit mode Maintenance "
                f"(the station is in {self.machine.mode.name.title()})"
            )
        if self.sequencer.busy or self._maintenance_busy:
            raise StationError(f"{kind.value} refused: the rig is busy")
        try:
            check_move(self.machine.mode, self.machine.state, kind)
        except IllegalMove as exc:
            raise StationError(str(exc)) from None
        missing = self.supervisor.interlock.missing(self.supervisor.snapshot(), kind)
        if missing:
            text = "; ".join(f"{p.value} does not hold ({d})" for p, d in missing)
            raise StationError(f"{kind.value} refused: {text}")

    @contextlib.asynccontextmanager
    async def _maintenance(self, kind: MoveKind) -> Any:
        self._require_maintenance(kind)
        self._maintenance_busy = True
        try:
            yield
        except (MotionError, MoveRejected) as exc:
            raise StationError(f"{kind.value} failed: {exc}") from exc
        finally:
            self._maintenance_busy = False

    async def home(self) -> float:
        """Home the rig (Maintenance mode only); returns the parked angle."""
        async with self._maintenance(MoveKind.HOME):
            return await self.rig.rail.home()

    async def jog(self, angle_deg: float) -> float:
        """Move the rail to ``angle_deg`` (Maintenance mode only); returns the settled angle."""
        async with self._maintenance(MoveKind.JOG):
            return await self.rig.rail.move_to(angle_deg, MoveKind.JOG)

    async def capture(self, out_dir: str | Path) -> Path:
        """Record an edge-capture/1 directory at the configured angles (Maintenance mode only)."""
        async with self._maintenance(MoveKind.JOG):
            frames: list[CaptureFrame] = []
            for angle in self.sequencer.angles_deg:
                await self.rig.rail.move_to(angle, MoveKind.JOG)
                try:
                    img = await self.camera.grab(
                        self.cfg.cycle.capture_average, self.cfg.cycle.camera_timeout_s
                    )
                except CameraError as exc:
                    raise StationError(f"capture at {angle:g} deg failed: {exc}") from exc
                frames.append(
                    CaptureFrame(
                        angle,
                        img.depth_m,
                        self._pose_now(angle),
                        img.timestamp,
                        name=f"depth_{angle:+.0f}.png".replace("+", ""),
                    )
                )
            await self.rig.rail.move_to(self.cfg.motion.rail.park_deg, MoveKind.JOG)
            return await asyncio.to_thread(write_capture, out_dir, Capture(self.camera.intrinsics, frames))


def _rmtree(p: Path) -> None:
    import shutil

    shutil.rmtree(p, ignore_errors=True)


__all__ = [
    "CycleReport",
    "ResultPublisher",
    "Station",
    "StationError",
    "StationObserver",
    "to_result",
    "wire_sequence",
]
