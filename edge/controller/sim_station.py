"""The simulated station: the real controller, fieldbus and pipeline around a simulated plant.

It is the hardware path (`edge.controller.assembly.assemble`, calibration included) with
``driver = "sim"`` in every hardware room: the rail on the simulated drive (``[motion]``), the
simulated D435i rendering the bag on the belt from where the rail truly is (``[camera]``; it
ray-casts in a process of its own unless ``[sim] render = "thread"``),
gpiozero's MockFactory pins (``[gpio] pin_factory = "mock"``), and the fieldbus on loopback.  Around
it, the simulated plant's actors (`edge.controller.sim_plant`):

* `LinePlc`: the warehouse PLC, a real Modbus client over loopback (`SimulatedPlc`) that scans,
  acknowledges results and beats its heartbeat, runs the line (conveyor in, stop, trigger) and
  plays the operator: Reset and Start after power-on, and after a fault the release of the e-stop,
  Clear, Reset, Start, as a person at the panel would after ``[sim] operator_delay_s``.
* `SimulatedConveyor`: random bags (`edge.vision.sim.random_scene`), framed by this station's rig.
* `RigAngleError`: the rail's fixed unknown angle error per capture angle, which the camera sees.
* the e-stop, guard and conveyor signals (`SimulatedPlantIO`).

With ``external_plc`` (`edge run --sim --external-plc`) there is no `LinePlc`: a real PLC, or a test
acting as one, runs the handshake, the commands, the heartbeat and the conveyor word against the
station's Modbus server, for commissioning.  Each arrival the station accepts places the next
random bag at the station before the camera's first view; a planned e-stop is released by the
simulated operator after ``[sim] operator_delay_s``, and Clear, Reset and Start are the PLC's.  It
runs in real time: the PLC's heartbeat and timeouts are real seconds.

`SimulatedStation` is the `Plant` it passes to the assembly.  Faults (`--faults`,
`edge.controller.fault_plan`) are injected through the `StationObserver` hooks, reaching the rail
and the camera only through their documented handles (`sim_drive`, `sim_camera`).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edge.clock import Clock, FixedClockSync, MonotonicClock, VirtualClock
from edge.config import StationConfig, fieldbus_settings
from edge.controller import assembly
from edge.controller import sequencer as sq
from edge.controller.assembly import StopSignals
from edge.controller.cycle import CycleReport
from edge.controller.fault_plan import NO_FAULTS, FaultName, FaultPlan
from edge.controller.journal import JournalDb, Record
from edge.controller.sim_plant import LinePlc, PlantSignals, RigAngleError, SimulatedConveyor
from edge.controller.station import Station
from edge.errors import EdgeError
from edge.fieldbus.factory import sim_config
from edge.fieldbus.registers import StatusBit
from edge.log import get_logger
from edge.motion.rig import Rig
from edge.motion.sim import SimFault, sim_drive
from edge.packml import State, UnitMode
from edge.results import Quality
from edge.safety.config import HeartbeatSource, SignalSource
from edge.safety.signals import SignalTable
from edge.safety.sim import SimulatedPlantIO
from edge.vision.camera.sim import ProcessRenderer, Renderer, ThreadRenderer, sim_camera

log = get_logger("sim")


class _Faults:
    """`StationObserver`: injects the planned faults and pairs each journal sequence with its bag."""

    def __init__(self, sim: SimulatedStation, plan: FaultPlan) -> None:
        self.sim = sim
        self.plan = plan
        self.truth_by_sequence: dict[int, dict[str, Any]] = {}
        self.done: dict[int, tuple[Record, CycleReport]] = {}
        self.done_event = asyncio.Event()
        self._tasks: set[asyncio.Task[None]] = set()
        self.injected: list[tuple[int, str]] = []

    def _later(self, coro: Any) -> None:
        t = asyncio.ensure_future(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)

    def on_arrival(self, sequence: int, bag: int) -> None:
        if self.sim.external_plc:
            # The PLC's conveyor brought a bag: it is at the station before the first view.
            placed = self.sim.conveyor.place_next()
            self._later(self.sim.conveyor.measure_truth(placed))
            log.info("sim_bag_delivered", bag=placed.number, sequence=sequence, by="external PLC")
        # Only the truth is kept: the bag's ray-casting scene goes when the bag leaves the station.
        if self.sim.conveyor.at_station is not None:
            self.truth_by_sequence[sequence] = self.sim.conveyor.at_station.truth

    async def on_step(self, sequence: int, bag: int, command: sq.Command) -> None:
        faults = self.plan.at(bag)
        if not faults:
            return
        first_angle_deg = self.sim.station.cfg.rig.angles_deg[0]
        first_move = isinstance(command, sq.MoveTo) and command.angle_deg == first_angle_deg
        if FaultName.ESTOP in faults and first_move:
            self._note(bag, "estop")
            self._later(self._press_estop())
        if FaultName.STALL in faults and first_move:
            self._note(bag, "stall")
            sim_drive(self.sim.station.rig.rail).inject(SimFault.STALL, after=5.0)
        if (
            FaultName.CAMERA_TIMEOUT in faults
            and isinstance(command, sq.Capture)
            and not self._noted(bag, "camera-timeout")
        ):
            self._note(bag, "camera-timeout")
            sim_camera(self.sim.station.camera).fail_for(self.sim.cfg.sim.camera_outage_s)
        if (
            FaultName.BAD_FRAME in faults
            and isinstance(command, sq.Capture)
            and not self._noted(bag, "bad-frame")
        ):
            self._note(bag, "bad-frame")
            sim_camera(self.sim.station.camera).corrupt_next()
        if FaultName.PLC_DISCONNECT in faults and isinstance(command, sq.Publish):
            self._note(bag, "plc-disconnect")
            self._later(self.sim.plc.go_offline(self.sim.cfg.sim.plc_outage_s))

    def _note(self, bag: int, what: str) -> None:
        self.injected.append((bag, what))
        log.warning("sim_fault_injected", bag=bag, fault=what)

    def _noted(self, bag: int, what: str) -> bool:
        return (bag, what) in self.injected

    async def _press_estop(self) -> None:
        await self.sim.clock.sleep(0.3)  # into the move
        self.sim.plant.estop_healthy = False
        log.warning("sim_operator", action="e-stop pressed")
        if self.sim.external_plc:  # the built-in PLC's operator is not there to release it
            await self.sim.clock.sleep(self.sim.cfg.sim.operator_delay_s)
            self.sim.plant.estop_healthy = True
            log.warning("sim_operator", action="e-stop released; Clear, Reset and Start are the PLC's")

    def on_cycle_done(self, sequence: int, bag: int, record: Record, report: CycleReport) -> None:
        self.done[sequence] = (record, report)
        self.done_event.set()

    async def aclose(self) -> None:
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)


@dataclass
class BagRow:
    """One line of the final table."""

    bag: int
    sequence: int
    status: str
    reason: str | None
    true_mm: tuple[float, float, float] | None
    measured_mm: tuple[float, float, float] | None
    quality: Quality | None  # as journalled: ok bags, and rejections that measured the bag
    cycle_s: float
    software_ms: float
    measure_ms: float  # the worker's whole time on the bag, views prepared during motion included
    finish_ms: float  # the part after the last view
    faults: list[str]
    acked: bool


@dataclass
class RunSummary:
    rows: list[BagRow]
    journal_counts: dict[str, int]
    recovered: list[int]
    republished: int
    modbus_port: int
    opcua_url: str | None
    state_dir: Path
    stopped_by_signal: bool = False


def _pick_port(requested: int | None, default: int) -> int:
    return default if requested is None else requested


def simulated_config(
    cfg: StationConfig,
    *,
    time_scale: float,
    seed: int,
    modbus_port: int | None = None,
    opcua_port: int | None = None,
    state_dir: Path | None = None,
    measure_worker: str | None = None,
    external_plc: bool = False,
) -> StationConfig:
    """``cfg`` on the simulated plant: ``driver = "sim"`` in every hardware room (motion, camera,
    ``pin_factory = "mock"``), the fieldbus on loopback (Modbus 5020, OPC UA 4840 unless given);
    at time scale 0 the worker yields by ``worker_nice`` alone (``worker_policy = "nice"``).
    ``external_plc``: Modbus keeps the configured ``bind_host`` and client lists, for a PLC elsewhere."""
    fb = sim_config(fieldbus_settings(cfg))
    modbus_update: dict[str, Any] = {"mode": "server", "port": _pick_port(modbus_port, 5020)}
    if external_plc:
        modbus_update["bind_host"] = cfg.modbus.bind_host
    modbus = fb.modbus.model_copy(update=modbus_update)
    opcua = fb.opcua.model_copy(update={"port": _pick_port(opcua_port, 4840), "anonymous": "read"})
    motion = cfg.motion.model_copy(
        update={
            "driver": "sim",
            "sim": cfg.motion.sim.model_copy(update={"time_scale": time_scale, "seed": seed}),
        }
    )
    station = cfg.station.model_copy(update={"state_dir": str(state_dir)} if state_dir else {})
    cycle_update: dict[str, Any] = {} if measure_worker is None else {"measure_worker": measure_worker}
    if time_scale == 0:
        # The virtual clock keeps the loop busy: a SCHED_IDLE worker would get no CPU beside it.
        cycle_update["worker_policy"] = "nice"
    cycle = cfg.cycle.model_copy(update=cycle_update)
    update = {"modbus": modbus, "opcua": opcua, "gpio": fb.gpio, "motion": motion, "station": station}
    camera = cfg.camera.model_copy(update={"driver": "sim"})
    return cfg.model_copy(update={**update, "camera": camera, "cycle": cycle})


class SimulatedStation:
    """Assemble, run and tear down the simulated station: the `Plant` it passes to `assemble`."""

    simulated = True
    pin_factory = None  # [gpio] pin_factory = "mock": the assembly opens it, as on a real station
    #: The simulated station stands in for a station whose clock NTP has set: the host it runs on is
    #: not that station, and a demo or a test reads alike on a host whose clock is not synchronised.
    clock_sync = FixedClockSync(True)

    def __init__(
        self,
        cfg: StationConfig,
        *,
        bags: int | None,
        faults: FaultPlan = NO_FAULTS,
        seed: int = 0,
        time_scale: float | None = None,
        modbus_port: int | None = None,
        opcua_port: int | None = None,
        state_dir: Path | None = None,
        measure_worker: str | None = None,
        external_plc: bool = False,
    ) -> None:
        if bags is not None and bags < 1:
            raise EdgeError(f"--bags {bags}: must be at least 1")
        scale = cfg.motion.sim.time_scale if time_scale is None else time_scale
        if external_plc:
            scale = 1.0 if time_scale is None else time_scale
            if scale != 1.0:
                raise EdgeError(
                    f"--time-scale {scale:g} with --external-plc: an external PLC runs in real time "
                    "(its heartbeat and timeouts are real seconds); leave --time-scale out"
                )
            if faults.needs_plc():
                raise EdgeError(
                    "--faults plc-disconnect needs the built-in PLC; with --external-plc, "
                    "disconnect the PLC itself"
                )
        if not math.isfinite(scale) or scale < 0:
            raise EdgeError(f"--time-scale {scale}: must be a finite number >= 0")
        self.external_plc = external_plc
        self.cfg = simulated_config(
            cfg,
            time_scale=scale,
            seed=seed,
            modbus_port=modbus_port,
            opcua_port=opcua_port,
            state_dir=state_dir,
            measure_worker=measure_worker,
            external_plc=external_plc,
        )
        self.bags = bags
        self.seed = seed
        self.clock: Clock = MonotonicClock() if scale == 1.0 else VirtualClock(time_scale=scale)
        self.signals = SignalTable()
        skip = {
            src.signal
            for src in (self.cfg.safety.plc_heartbeat_fresh, self.cfg.safety.conveyor_stopped)
            if isinstance(src, HeartbeatSource | SignalSource) and src.signal.startswith("plc.")
        }
        self.plant = SimulatedPlantIO(self.cfg.safety, PlantSignals(self.signals, skip), clock=self.clock)  # type: ignore[arg-type]
        self.conveyor = SimulatedConveyor(self.cfg, seed, self.clock)
        self.angle_error = RigAngleError(np.random.default_rng(seed + 7), self.cfg.sim.max_angle_error_deg)
        self.observer = _Faults(self, faults)
        self._stop = StopSignals()
        self._parts = contextlib.AsyncExitStack()
        self._plant_task: asyncio.Task[None] | None = None

    @property
    def state_dir(self) -> Path:
        return Path(self.cfg.station.state_dir)

    @property
    def stopped_by_signal(self) -> bool:
        return self._stop.by_signal

    def camera_parts(self, rig: Rig) -> dict[str, Any]:
        """The simulated camera renders the bag at the station from where the rail truly is."""
        drive = sim_drive(rig.rail)

        def true_angle() -> float:
            pos = drive.true_position
            return pos + self.angle_error(pos)

        renderer: Renderer = ThreadRenderer()
        if self.cfg.sim.render == "process":
            cycle = self.cfg.cycle  # it runs below the station as the measurement worker does
            renderer = ProcessRenderer(cycle.worker_nice, idle=cycle.worker_policy == "idle")
            renderer.start()  # its imports overlap the station's start
        return {
            "scene": self.conveyor.prepared,
            "clock": self.clock,
            "true_angle_deg": true_angle,
            "seed": self.seed + 11,
            "renderer": renderer,
        }

    async def assemble(self) -> Station:
        """Build the station on the simulated plant, starting neither its fieldbus nor its tasks (no
        sockets; the worker is started).  `aclose` closes it; tests drive the parts themselves."""
        self._use(await self._parts.enter_async_context(assembly.assemble(self.cfg, self)))
        return self.station

    async def aclose(self) -> None:
        """Close what `assemble` opened, newest first."""
        await self._parts.aclose()

    def _use(self, parts: assembly.Assembly) -> None:
        self.station = parts.station
        self.hub = parts.hub

    @property
    def modbus_port(self) -> int:
        from edge.fieldbus.modbus_server import ModbusServer

        for ep in self.hub.endpoints:
            if isinstance(ep, ModbusServer):
                return ep.port
        return 0

    @property
    def opcua_url(self) -> str | None:
        from edge.fieldbus.threaded import unwrap

        for ep in map(unwrap, self.hub.endpoints):
            if ep.name == "opcua":  # in this process or in its own (`ProcessEndpoint`)
                return getattr(ep, "endpoint_url", None)
        return None

    def request_stop(self) -> None:
        self._stop.request()

    async def run(
        self,
        *,
        on_progress: Callable[[int], None] | None = None,
        on_done: Callable[[], Awaitable[None]] | None = None,
    ) -> RunSummary:
        """Run until ``bags`` bags are final and acknowledged (or until `request_stop`).

        ``on_done`` runs after the last bag, while every server still answers (tests read the
        registers and the OPC UA nodes there)."""
        self._stop.catch()
        async with contextlib.AsyncExitStack() as stack:
            stack.callback(self._stop.release)  # if the start fails (the line releases it first)
            await self._open(stack)
            async with contextlib.AsyncExitStack() as line:
                line_task = await self._open_line(line, on_progress)
                await self._stop.until_stopped(self.station, line_task)
                if on_done is not None and self.station.failure is None:
                    await on_done()
            rows = self._rows()  # after the line, before the station closes
        return self._summary(rows)

    async def _open(self, stack: contextlib.AsyncExitStack) -> None:
        """The station assembled around the plant, the plant's I/O running, and the station started."""
        stack.push_async_callback(self._stop_plant)  # last to go: the plant outlives the station
        parts = await stack.enter_async_context(assembly.assemble(self.cfg, self))
        self._use(parts)
        self.plant.publish()  # the e-stop and guard are read before the supervisor's first poll
        self._plant_task = asyncio.ensure_future(self.plant.run())
        await parts.start()

    async def _stop_plant(self) -> None:
        if self._plant_task is not None:
            self._plant_task.cancel()
            await asyncio.gather(self._plant_task, return_exceptions=True)

    async def _open_line(
        self, line: contextlib.AsyncExitStack, on_progress: Callable[[int], None] | None
    ) -> asyncio.Task[None]:
        """The PLC and the conveyor; closed newest first: the signals, the line, the faults, the PLC."""
        if self.external_plc:
            log.warning(
                "sim_waiting_for_external_plc", modbus=f"{self.cfg.modbus.bind_host}:{self.modbus_port}"
            )
            line.push_async_callback(self.observer.aclose)
            task = asyncio.ensure_future(self._external_line(on_progress))
            line.push_async_callback(_cancelled, task)
            line.callback(self._stop.release)
            return task
        self.plc = LinePlc("127.0.0.1", self.modbus_port, cfg=self.cfg, clock=self.clock, plant=self.plant)
        await self.plc.start()
        line.push_async_callback(self.plc.aclose)
        line.push_async_callback(self.observer.aclose)
        task = asyncio.ensure_future(self._line(on_progress))
        line.push_async_callback(_cancelled, task)
        line.callback(self._stop.release)  # first: a second Ctrl-C interrupts the shutdown
        return task

    def _summary(self, rows: list[BagRow]) -> RunSummary:
        """What the run left in the journal, read back (without recovering: a bag cut short by a
        signal stays pending, for the next start to finalise and publish)."""
        db = JournalDb(self.state_dir / self.cfg.journal.file)
        try:
            journal_counts = db.counts()
            acked = {r.sequence for r in db.history() if r.acked}
        finally:
            db.close()
        for row in rows:
            row.acked = row.sequence in acked
        if self.station.failure is not None:
            raise EdgeError(f"the station stopped on an internal failure: {self.station.failure}")
        return RunSummary(
            rows,
            journal_counts,
            self.station.recovered,
            self.station.publisher.republished,
            self.modbus_port,
            self.opcua_url,
            self.state_dir,
            self.stopped_by_signal,
        )

    async def _line(self, on_progress: Callable[[int], None] | None) -> None:
        """The conveyor and the PLC's line logic: one bag at a time, each after the last was acked."""
        n = 0
        obs = self.observer
        while self.bags is None or n < self.bags:
            # Wait for the station to be ready (Execute, not busy) with nothing left to acknowledge.
            while not (
                self.plc.state is State.EXECUTE
                and self.plc.bit(StatusBit.READY)
                and not self.plc.bit(StatusBit.RESULT_VALID)
                and self.station.publisher.pending == 0
            ):
                if self.plc.unit_mode is not UnitMode.PRODUCTION:  # the line does not stop for it
                    sim = self.cfg.sim
                    await self.plc.pass_bag(self.conveyor, sim.transport_s, sim.maintenance_gap_s)
                else:
                    await self.plc.next_scan()  # the line's logic runs on what the scan read
            self.plant.conveyor_running = True
            self.conveyor.at_station = None
            bag = await self.conveyor.next_bag()
            await self.clock.sleep(self.cfg.sim.transport_s)
            self.plant.conveyor_running = False
            await self.clock.sleep(0.3)  # the PLC sees the conveyor at rest, then reports the bag
            n += 1
            done_before = len(obs.done)
            log.info(
                "sim_bag_delivered",
                bag=n,
                truth_mm=[round(bag.truth[k], 1) for k in ("length_mm", "width_mm", "height_mm")],
            )
            await self.plc.trigger_bag()
            while len(obs.done) == done_before:
                obs.done_event.clear()
                await obs.done_event.wait()
            if on_progress is not None:
                on_progress(n)
        # The last result must be acknowledged before the run counts as done.
        while self.station.publisher.pending:
            await self.clock.sleep(0.1)

    async def _external_line(self, on_progress: Callable[[int], None] | None) -> None:
        """With an external PLC: count the bags it brings until ``bags`` are final and acknowledged."""
        obs = self.observer
        while self.bags is None or len(obs.done) < self.bags:
            obs.done_event.clear()
            await obs.done_event.wait()
            if on_progress is not None:
                on_progress(len(obs.done))
        while self.station.publisher.pending:
            await self.clock.sleep(0.1)

    def _rows(self) -> list[BagRow]:
        rows = []
        faults_by_bag: dict[int, list[str]] = {}
        for b, what in self.observer.injected:
            faults_by_bag.setdefault(b, []).append(what)
        for seq in sorted(self.observer.done):
            rec, rep = self.observer.done[seq]
            truth_d = self.observer.truth_by_sequence.get(seq)
            truth = (
                None
                if truth_d is None or "length_mm" not in truth_d  # an external PLC's bag not yet measured
                else tuple(round(float(truth_d[k]), 1) for k in ("length_mm", "width_mm", "height_mm"))
            )
            meas = None
            if (
                rec.status == "ok"
                and rec.length_mm is not None
                and rec.width_mm is not None
                and rec.height_mm is not None
            ):
                meas = (rec.length_mm, rec.width_mm, rec.height_mm)
            rows.append(
                BagRow(
                    bag=rep.bag,
                    sequence=seq,
                    status=rec.status or "pending",
                    reason=rec.reason,
                    true_mm=truth,  # type: ignore[arg-type]
                    measured_mm=meas,
                    quality=rec.quality,
                    cycle_s=(rec.cycle_time_ms or 0) / 1000.0,
                    software_ms=rep.software_s * 1000.0,
                    measure_ms=rep.worker_ms,
                    finish_ms=rep.finish_ms,
                    faults=faults_by_bag.get(rep.bag, []),
                    acked=False,
                )
            )
        return rows


async def _cancelled(task: asyncio.Task[None]) -> None:
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
