"""The station controller's asyncio shell: it feeds the pure machines and carries out their commands.

Two pure machines decide everything: `edge.packml.PackMLMachine` (the unit's state and mode) and
`edge.controller.sequencer.CycleSequencer` (one bag's cycle).  `Station` only moves events between
them and the plant, in a handful of tasks:

* events: the fieldbus stream (commands, arrivals, acks, the PLC heartbeat into the signal table);
* packml: `edge.controller.acting.PackMLRunner` applies commands in order and runs each acting
  state's work (`edge.packml.ACTING_WORK`: Resetting homes the rig, Aborting stops and de-energises
  it, Clearing resets the interlock latch);
* cycle: `edge.controller.cycle.CycleRunner` takes arrivals one at a time and executes the
  sequencer's commands (the views through `edge.controller.views`);
* publisher: `edge.controller.publisher.ResultPublisher` shows the oldest unacknowledged journalled
  result on the buses until the PLC acknowledges it, then the next;
* status: refreshes the buses' status and turns a latched interlock fault into PackML Abort;
* loop lag: `edge.controller.loop_lag.LoopLagMonitor` notes how late the loop wakes (in `edge status`,
  and logged past ``[cycle] loop_stall_ms``);
* the safety supervisor's own watch loop.

The maintenance API the technician's CLI calls is `Station.maintenance`
(`edge.controller.maintenance`), served on the local control socket by `edge.controller.control`.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from edge.clock import Clock
from edge.config import StationConfig
from edge.controller import sequencer as sq
from edge.controller.about import StationAbout
from edge.controller.acting import PackMLRunner, trip_rig
from edge.controller.control import StationControl
from edge.controller.cycle import CycleRunner, StationObserver
from edge.controller.disk import FreeMb, JournalFloor, free_mb
from edge.controller.journal import Journal
from edge.controller.loop_lag import LoopLagMonitor
from edge.controller.maintenance import StationMaintenance
from edge.controller.measure import MeasureWorker
from edge.controller.publisher import ResultPublisher, bus_status
from edge.controller.views import ViewCapture
from edge.errors import EdgeError
from edge.fieldbus.base import (
    BagArrived,
    CommandReceived,
    Fieldbus,
    FieldbusEvent,
    InputChanged,
    PeerHeartbeat,
    PeerSignal,
    ResultAcknowledged,
    StationStatus,
)
from edge.fleet.edge_node import SparkplugEdgeNode
from edge.log import RepeatLimiter, get_logger
from edge.maintenance.control import ControlServer
from edge.motion.rig import Rig
from edge.packml import (
    Command,
    PackMLMachine,
    aborts_on_fault,
)
from edge.safety.config import HeartbeatSource, SignalSource
from edge.safety.signals import SignalTable
from edge.safety.supervisor import SafetySupervisor
from edge.vision.camera.base import DepthCamera

if TYPE_CHECKING:
    from edge.controller.metrics import MetricsEndpoint

log = get_logger("station")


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
        fleet: SparkplugEdgeNode | None = None,
        free: FreeMb = free_mb,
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
        self.fleet = fleet
        self._fleet_task: asyncio.Task[None] | None = None
        self.machine = PackMLMachine()
        self.sequencer = sq.CycleSequencer(cfg.rig.angles_deg)
        self.publisher = ResultPublisher(journal, fieldbus, clock)
        self.loop_lag = LoopLagMonitor(cfg.cycle.loop_stall_ms)
        self.disk = JournalFloor(
            Path(cfg.station.state_dir), cfg.journal.min_free_mb, supervisor.interlock, clock.now, free=free
        )
        self.packml = PackMLRunner(
            machine=self.machine, sequencer=self.sequencer, supervisor=supervisor, rig=rig, clock=clock
        )
        self.packml.refuse_reset = self.disk.check  # Clear and Reset wait for room on the disk
        self._free = free
        src = cfg.safety.plc_heartbeat_fresh
        self._hb_signal = src.signal if isinstance(src, HeartbeatSource | SignalSource) else None
        self.cycle, self.maintenance = self._wire(observer)
        self._tasks: list[asyncio.Task[Any]] = []
        self._last_status: StationStatus | None = None
        self._status_repeats = RepeatLimiter(every_s=10.0)
        self.recovered: list[int] = []
        self._closing = False
        self._control: ControlServer | None = None
        self.metrics: MetricsEndpoint | None = None  # [metrics] enabled
        self._failure: BaseException | None = None
        self.failed = asyncio.Event()
        self._trip_task: asyncio.Future[None] | None = None

    def __repr__(self) -> str:
        return f"<Station {self.machine.state.name} {self.sequencer!r}>"

    def _wire(self, observer: StationObserver | None) -> tuple[CycleRunner, StationMaintenance]:
        """The cycle runner and the maintenance API, sharing the machine, the rig and the camera."""
        cfg, park_deg = self.cfg, self.cfg.motion.rail.park_deg
        views = ViewCapture(
            self.camera,
            self.rig.rail,
            cfg.rig,
            cfg.cycle,
            journal_min_free_mb=cfg.journal.min_free_mb,
            free=self._free,
        )
        cycle = CycleRunner(
            cycle=cfg.cycle,
            park_deg=park_deg,
            state_dir=Path(cfg.station.state_dir),
            clock=self.clock,
            machine=self.machine,
            sequencer=self.sequencer,
            supervisor=self.supervisor,
            rig=self.rig,
            views=views,
            measurer=self.measurer,
            journal=self.journal,
            publisher=self.publisher,
            observer=observer,
            floor=self.disk,
        )
        about = StationAbout(
            signals=self.signals,
            heartbeat_signal=self._hb_signal,
            now_s=self.clock.now,
            state_dir=cfg.station.state_dir,
            endpoints=lambda: getattr(self.fieldbus, "endpoints", ()),
        )
        maintenance = StationMaintenance(
            machine=self.machine,
            packml=self.packml,
            cycle=cycle,
            supervisor=self.supervisor,
            rig=self.rig,
            views=views,
            park_deg=park_deg,
            link=self.fleet.link_status if self.fleet is not None else None,
            loop=self.loop_lag.status,
            about=about,
        )
        return cycle, maintenance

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
        self.disk.check()  # below the floor: the fault is latched before the first bag
        await self.measurer.start()
        spawn = self._spawn
        spawn(self.supervisor.run(), "supervisor")
        spawn(self._events(), "events")
        spawn(self.packml.run(), "packml")
        spawn(self.publisher.run(), "publisher")
        spawn(self.cycle.run(), "cycle")
        spawn(self._status_loop(), "status")
        spawn(self.loop_lag.run(), "loop lag")
        if self.fleet is not None:
            # Not a station task: MQTT trouble is the fleet link's to log and retry, never a station fault.
            self._fleet_task = asyncio.ensure_future(self.fleet.run())
            self._fleet_task.set_name("station sparkplug")
        await self._open_control_channel()
        if self.cfg.metrics.enabled:  # prometheus-client is imported only then
            from edge.controller.metrics import serve_metrics

            self.metrics = serve_metrics(self, self.cfg.metrics)
        log.info(
            "station_started",
            state=self.machine.state.name,
            angles_deg=list(self.sequencer.angles_deg),
            last_sequence=await self.journal.last_sequence(),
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
            self._trip_task = asyncio.ensure_future(trip_rig(self.rig, "station task failed"))

    @property
    def failure(self) -> BaseException | None:
        return self._failure

    async def _open_control_channel(self) -> None:
        """Serve the technician's CLI on the local socket; a station that cannot still measures bags."""
        server = ControlServer.from_config(
            StationControl(self.maintenance), self.cfg.control, self.cfg.station.state_dir
        )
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
        self._closing = self.cycle.closing = True
        log.info("station_stopping", phase=self.sequencer.phase.value)
        if self._control is not None:
            await self._control.aclose()
            self._control = None
        if self.metrics is not None:
            await self.metrics.aclose()
            self.metrics = None
        await trip_rig(self.rig, "station shutting down")
        if self.sequencer.busy:
            # The stopped move (or the measurement under way) ends the bag; give it a moment to
            # journal its final record, so the bag is not left for the next start to recover.
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(grace_s):
                    await self._until_recorded()
        await self._stop_fleet(grace_s)
        for t in self._tasks:
            t.cancel()
        acting = self.packml.acting
        if acting is not None:
            acting.cancel()
        await asyncio.gather(*self._tasks, *([acting] if acting else []), return_exceptions=True)
        self._tasks.clear()
        try:
            await self.rig.aclose()
        finally:
            self.supervisor.close()
            await self.measurer.aclose()
            await self.camera.aclose()
            await self.journal.aclose()
            log.info("station_stopped")

    async def _stop_fleet(self, grace_s: float) -> None:
        """End the Sparkplug session cleanly before the journal closes: what the journal holds is
        forwarded first (for up to ``grace_s``; the rest goes at the next start), then the NDEATH."""
        task, self._fleet_task = self._fleet_task, None
        if task is not None and self.fleet is not None:
            if not await self.fleet.flush(grace_s):
                log.warning(
                    "sparkplug_backlog_at_stop", backlog=self.fleet.backlog, action="sent at the next start"
                )
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    async def _until_recorded(self) -> None:
        while self.sequencer.phase not in (sq.Phase.READY, sq.Phase.PUBLISHING, sq.Phase.WAIT_ACK):
            await asyncio.sleep(0.01)

    # -- events in ---------------------------------------------------------------------------------

    async def _events(self) -> None:
        async for event in self.fieldbus.events():
            self.handle_event(event)

    def handle_event(self, event: FieldbusEvent) -> None:
        """One event from the buses (what the events task does with each; tests call it directly)."""
        if isinstance(event, PeerHeartbeat):
            if self._hb_signal is not None:
                self.signals.set(self._hb_signal, event.value, self.clock.now())
        elif isinstance(event, ResultAcknowledged):
            self.publisher.ack(event.sequence)
        elif isinstance(event, BagArrived):
            if self.cycle.arrive(event.source, event.tracking_id).accepted:  # refusals: logged there
                log.info("bag_arrival_reported", source=event.source, tracking_id=event.tracking_id)
        elif isinstance(event, CommandReceived):
            self.packml.submit(event.command, event.source)
        elif isinstance(event, PeerSignal):
            # e.g. the PLC's conveyor_running register -> signal plc.conveyor_running ([safety]).
            self.signals.set(f"plc.{event.name}", bool(event.value), self.clock.now())
        elif isinstance(event, InputChanged):
            log.debug("input_changed", input=event.name, active=event.active)

    # -- PackML ------------------------------------------------------------------------------------

    async def command(self, cmd: Command | int, source: str = "cli") -> bool:
        """A PackML command, as the PLC or SCADA would send it; returns whether it was legal."""
        return self.packml.judge(Command(cmd), source)

    # -- status ------------------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """Everything a technician asks first, as plain data (`StationMaintenance.status`)."""
        return self.maintenance.status()

    def station_status(self) -> StationStatus:
        """The status the buses show now."""
        status = bus_status(
            self.machine.state,
            self.machine.mode,
            self.supervisor.status(),
            self.rig,
            busy=self.sequencer.busy,
            idle=self.cycle.idle,
        )
        status = replace(status, last_command=self.packml.last_outcome, arrivals=self.cycle.arrival_counts())
        if self.fleet is None:
            return status
        link = self.fleet.link_status()
        return replace(
            status, sparkplug_state=link["state"], sparkplug_backlog=min(link["backlog"], 0xFFFFFFFF)
        )

    async def _status_loop(self) -> None:
        while True:
            latched = self.supervisor.interlock.latched
            if latched is not None and aborts_on_fault(self.machine.state):
                log.error(
                    "abort_on_fault", code=int(latched.code), fault=latched.code.name, cause=latched.cause
                )
                self.packml.apply(Command.ABORT, "interlock")
            status = self.station_status()
            if status != self._last_status:
                await self._show_status(status)
            await self.clock.sleep(self.cfg.cycle.status_period_s)

    async def _show_status(self, status: StationStatus) -> None:
        """The status on every bus.  A bus that refuses it is logged (once every 10 s at most) and
        asked again at the next refresh: a display that fails must not stop the station."""
        if self.fleet is not None:
            self.fleet.set_status(status)
        try:
            await self.fieldbus.set_status(status)
        except EdgeError as exc:
            self._status_repeats.log(log, "error", "status_not_shown", error=str(exc))
            return
        self._status_repeats.clear("status_not_shown")
        self._last_status = status


__all__ = ["Station"]
