"""The simulated station: the real controller, fieldbus and pipeline around a simulated plant.

Everything the controller talks to is the product code it uses on a real station (the Modbus
server, the OPC UA server, the safety supervisor, the rail axis, the measurement worker, the
journal); only the plant behind it is simulated:

* `LinePlc`: the warehouse PLC, a real Modbus client over loopback (`SimulatedPlc`) that scans,
  acknowledges results and beats its heartbeat, runs the line (conveyor in, stop, trigger) and
  plays the operator: Reset and Start after power-on, and after a fault the release of the e-stop,
  Clear, Reset, Start, as a person at the panel would after ``[sim] operator_delay_s``.
* `SimulatedConveyor`: random bags (`edge.vision.sim.random_scene`), framed by this station's rig.
* the rail on the simulated drive, with a fixed unknown angle error per capture angle;
* the simulated depth camera rendering the bag on the belt from where the rail really is;
* the e-stop, guard and conveyor signals (`SimulatedPlantIO`), and gpiozero's MockFactory pins.

Faults (`--faults`, `edge.controller.fault_plan`) are injected through the `StationObserver` hooks.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edge.clock import Clock, MonotonicClock, VirtualClock, hold_time
from edge.config import StationConfig, fieldbus_settings
from edge.controller import sequencer as sq
from edge.controller.cycle import CycleReport
from edge.controller.fault_plan import NO_FAULTS, FaultName, FaultPlan
from edge.controller.journal import Journal, JournalDb, Record
from edge.controller.measure import MeasureWorker
from edge.controller.station import Station, catch_stop_signals, release_stop_signals
from edge.errors import EdgeError
from edge.fieldbus.factory import build_hub, sim_config
from edge.fieldbus.registers import BY_NAME, StatusBit
from edge.fieldbus.sim import SimulatedPlc
from edge.gpio.factory import make_pin_factory
from edge.log import get_logger
from edge.motion.drivers import open_rig
from edge.motion.sim import SimAxisDriver, SimFault
from edge.packml import Command, State
from edge.results import Quality
from edge.safety import build_supervisor
from edge.safety.config import HeartbeatSource, SignalSource
from edge.safety.signals import SignalTable, SignalValue
from edge.safety.sim import SimulatedPlantIO
from edge.vision.camera.sim import SimDepthCamera
from edge.vision.sim import PreparedScene, SceneSpec, prepare_scene, random_scene, scene_truth

log = get_logger("sim")


class _PlantSignals:
    """The plant's writes into the signal table, minus the PLC's: on the simulated station the
    heartbeat and the conveyor state arrive the real way, over Modbus from `LinePlc` (registers
    102..103), so a PLC outage makes them stale."""

    def __init__(self, table: SignalTable, skip: set[str]) -> None:
        self._table = table
        self._skip = skip

    def set(self, name: str, value: SignalValue, now_s: float) -> None:
        if name not in self._skip:
            self._table.set(name, value, now_s)

    def get(self, name: str) -> Any:
        return self._table.get(name)


class RigAngleError:
    """The rail's mechanical angle error: fixed per station, smooth in angle, unknown to the pose."""

    def __init__(self, rng: np.random.Generator, max_deg: float) -> None:
        # Errors at -60, 0, +60 deg, interpolated by the parabola through them.
        self._e = [float(rng.uniform(-max_deg, max_deg)) for _ in range(3)]

    def __call__(self, angle_deg: float) -> float:
        x = angle_deg / 60.0
        em, e0, ep = self._e
        return e0 + 0.5 * (ep - em) * x + 0.5 * (ep + em - 2 * e0) * x * x


@dataclass
class SimBag:
    number: int
    spec: SceneSpec
    prepared: PreparedScene
    truth: dict[str, Any]


class SimulatedConveyor:
    """Brings random bags to the station; the bag at the station is what the camera renders."""

    def __init__(self, cfg: StationConfig, seed: int) -> None:
        self._cfg = cfg
        self._rng = np.random.default_rng(seed)
        self.at_station: SimBag | None = None
        self.delivered = 0

    def prepared(self) -> PreparedScene | None:
        return self.at_station.prepared if self.at_station is not None else None

    async def next_bag(self) -> SimBag:
        """Place the next random bag at the station (built in a thread: ray-casting scenes take time)."""
        cut = bool(self._rng.random() < self._cfg.sim.cut_fraction)
        rig = self._cfg.rig
        spec = random_scene(
            self._rng,
            cut=cut,
            angles_deg=tuple(rig.angles_deg),
            max_angle_error_deg=0.0,
            radius_m=rig.radius_m,
            axis_height_m=rig.axis_height_m,
        )
        prepared = await asyncio.to_thread(prepare_scene, spec)
        self.delivered += 1
        bag = SimBag(self.delivered, spec, prepared, scene_truth(spec))
        bag.truth["cut"] = cut
        self.at_station = bag
        return bag


class LinePlc(SimulatedPlc):
    """The warehouse PLC and its operator (see the module docstring)."""

    def __init__(self, host: str, port: int, *, station: SimulatedStation) -> None:
        cfg = station.cfg
        super().__init__(
            host,
            port,
            word_order=cfg.modbus.word_order,
            poll_interval_s=cfg.sim.plc_poll_s,
            sleep=station.clock.sleep,
            conveyor_running=lambda: station.plant.conveyor_running,
        )
        self.sim = station
        self.clock = station.clock
        self.online = True
        self.state = State.STOPPED
        self.status_bits = 0
        self._last_command: tuple[State, float] | None = None
        self._closing = False

    async def aclose(self) -> None:
        # pymodbus can swallow a cancellation that lands inside a request, so the loop also has a
        # flag, and the cancel is repeated until the task has really ended.
        self._closing = True
        task = self._task
        while task is not None and not task.done():
            task.cancel()
            await asyncio.wait({task}, timeout=0.2)
        self._task = None
        await super().aclose()

    async def _run(self) -> None:
        while not self._closing:
            if self.online:
                with hold_time(self.clock):
                    try:
                        await self.poll_once()
                        rr = await self._client.read_holding_registers(0, count=4)
                    except Exception as exc:  # pymodbus raises its own types for a dropped link
                        log.warning("sim_plc_poll_failed", error=f"{type(exc).__name__}: {exc}")
                    else:
                        if not rr.isError():
                            self.state = State(rr.registers[BY_NAME["packml_state"].address])
                            self.status_bits = rr.registers[BY_NAME["status_bits"].address]
                    await self._operate()
            await self._sleep(self.poll_interval_s)

    def bit(self, bit: int) -> bool:
        return bool(self.status_bits >> bit & 1)

    async def _operate(self) -> None:
        """The operator at the panel: bring the station to Execute, recover it after a fault."""
        cmd = {
            State.STOPPED: Command.RESET,
            State.IDLE: Command.START,
            State.COMPLETE: Command.RESET,
            State.ABORTED: Command.CLEAR,
        }.get(self.state)
        if cmd is None:
            return
        now = self.clock.now()
        if self.state is State.ABORTED:
            plant = self.sim.plant
            if self._last_command is None or self._last_command[0] is not State.ABORTED:
                self._last_command = (State.ABORTED, now)  # the operator walks over...
                return
            if now - self._last_command[1] < self.sim.cfg.sim.operator_delay_s:
                return
            if not plant.estop_healthy:
                plant.estop_healthy = True
                log.info("sim_operator", action="e-stop released")
                self._last_command = (State.ABORTED, now - self.sim.cfg.sim.operator_delay_s + 0.5)
                return
        elif (
            self._last_command is not None
            and self._last_command[0] is self.state
            and now - self._last_command[1] < 2.0
        ):
            return  # sent already; give the station its time
        log.info("sim_operator", action=cmd.name.lower(), state=self.state.name)
        await self.send_command(cmd)
        self._last_command = (self.state, now)

    async def go_offline(self, seconds: float) -> None:
        """The PLC drops off the network (cable, switch, PLC in STOP) and comes back."""
        log.warning("sim_plc_offline", seconds=seconds)
        self.online = False
        if self._client is not None:
            self._client.close()
        await self.clock.sleep(seconds)
        from pymodbus.client import AsyncModbusTcpClient

        self._client = AsyncModbusTcpClient(
            self.host, port=self.port, timeout=2, retries=0, reconnect_delay=0
        )
        with hold_time(self.clock):
            ok = await self._client.connect()
        log.info("sim_plc_online", connected=ok)
        self.online = True

    async def trigger_bag(self) -> None:
        with hold_time(self.clock):
            await self.trigger()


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
        # Only the truth is kept: the bag's ray-casting scene goes when the bag leaves the station.
        if self.sim.conveyor.at_station is not None:
            self.truth_by_sequence[sequence] = self.sim.conveyor.at_station.truth

    async def on_step(self, sequence: int, bag: int, command: sq.Command) -> None:
        faults = self.plan.at(bag)
        if not faults:
            return
        first_move = isinstance(command, sq.MoveTo) and command.angle_deg == self.sim.cfg.rig.angles_deg[0]
        if FaultName.ESTOP in faults and first_move:
            self._note(bag, "estop")
            self._later(self._press_estop())
        if FaultName.STALL in faults and first_move:
            self._note(bag, "stall")
            driver = self.sim.station.rig.rail.driver
            assert isinstance(driver, SimAxisDriver)
            driver.inject(SimFault.STALL, after=5.0)
        if (
            FaultName.CAMERA_TIMEOUT in faults
            and isinstance(command, sq.Capture)
            and not self._noted(bag, "camera-timeout")
        ):
            self._note(bag, "camera-timeout")
            self.sim.camera.fail_for(self.sim.cfg.sim.camera_outage_s)
        if (
            FaultName.BAD_FRAME in faults
            and isinstance(command, sq.Capture)
            and not self._noted(bag, "bad-frame")
        ):
            self._note(bag, "bad-frame")
            self.sim.camera.corrupt_next()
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


class SimulatedStation:
    """Assemble, run and tear down the simulated station."""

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
    ) -> None:
        if bags is not None and bags < 1:
            raise EdgeError(f"--bags {bags}: must be at least 1")
        scale = cfg.motion.sim.time_scale if time_scale is None else time_scale
        if not math.isfinite(scale) or scale < 0:
            raise EdgeError(f"--time-scale {scale}: must be a finite number >= 0")
        fb = sim_config(fieldbus_settings(cfg))
        cfg = cfg.model_copy(update={"modbus": fb.modbus, "opcua": fb.opcua, "gpio": fb.gpio})
        modbus = cfg.modbus.model_copy(update={"mode": "server", "port": _pick_port(modbus_port, 5020)})
        opcua = cfg.opcua.model_copy(update={"port": _pick_port(opcua_port, 4840), "anonymous": "read"})
        motion = cfg.motion.model_copy(
            update={
                "driver": "sim",
                "sim": cfg.motion.sim.model_copy(update={"time_scale": scale, "seed": seed}),
            }
        )
        station_sec = cfg.station.model_copy(update={"state_dir": str(state_dir)} if state_dir else {})
        cycle = (
            cfg.cycle
            if measure_worker is None
            else cfg.cycle.model_copy(update={"measure_worker": measure_worker})
        )
        self.cfg: StationConfig = cfg.model_copy(
            update={
                "modbus": modbus,
                "opcua": opcua,
                "motion": motion,
                "station": station_sec,
                "cycle": cycle,
            }
        )
        self.bags = bags
        self.plan = faults
        self.seed = seed
        self.clock: Clock = MonotonicClock() if scale == 1.0 else VirtualClock(time_scale=scale)
        self.signals = SignalTable()
        skip = {
            src.signal
            for src in (self.cfg.safety.plc_heartbeat_fresh, self.cfg.safety.conveyor_stopped)
            if isinstance(src, HeartbeatSource | SignalSource) and src.signal.startswith("plc.")
        }
        self.plant = SimulatedPlantIO(self.cfg.safety, _PlantSignals(self.signals, skip), clock=self.clock)  # type: ignore[arg-type]
        self.conveyor = SimulatedConveyor(self.cfg, seed)
        self.angle_error = RigAngleError(np.random.default_rng(seed + 7), self.cfg.sim.max_angle_error_deg)
        self._stop = asyncio.Event()
        self.stopped_by_signal = False
        self.measurer = MeasureWorker(self.cfg, self.cfg.cycle.measure_worker)  # started by `run`, first

    @property
    def state_dir(self) -> Path:
        return Path(self.cfg.station.state_dir)

    async def assemble(self) -> Station:
        """Build the station on the simulated plant, starting nothing (no sockets, no tasks).

        `run` starts what this builds; tests drive the parts themselves (the plant, the station)."""
        cfg = self.cfg
        pins = make_pin_factory("mock")
        self.supervisor = build_supervisor(
            cfg.safety, clock=self.clock, signals=self.signals, pin_factory=pins
        )
        self.rig = await open_rig(cfg.motion, clock=self.clock, gate=self.supervisor, pin_factory=pins)
        self.supervisor.attach(self.rig)
        rail = self.rig.rail

        def true_angle() -> float:
            driver = rail.driver
            pos = driver.true_position if isinstance(driver, SimAxisDriver) else rail.position_deg
            return pos + self.angle_error(pos)

        self.camera = SimDepthCamera(
            self.conveyor.prepared, true_angle, clock=self.clock, seed=self.seed + 11
        )
        self.hub = build_hub(fieldbus_settings(cfg), sim=True, pin_factory=pins)
        self.journal = Journal(self.state_dir / cfg.journal.file)
        self.observer = _Faults(self, self.plan)
        self.station = Station(
            cfg,
            clock=self.clock,
            fieldbus=self.hub,
            rig=self.rig,
            supervisor=self.supervisor,
            signals=self.signals,
            camera=self.camera,
            journal=self.journal,
            measurer=self.measurer,
            observer=self.observer,
        )
        return self.station

    @property
    def modbus_port(self) -> int:
        from edge.fieldbus.modbus_server import ModbusServer

        for ep in self.hub.endpoints:
            if isinstance(ep, ModbusServer):
                return ep.port
        return 0

    @property
    def opcua_url(self) -> str | None:
        from edge.fieldbus.opcua_server import OpcUaServer

        for ep in self.hub.endpoints:
            if isinstance(ep, OpcUaServer):
                return ep.endpoint_url
        return None

    def request_stop(self) -> None:
        self._stop.set()

    async def run(
        self,
        *,
        on_progress: Callable[[int], None] | None = None,
        on_done: Callable[[], Awaitable[None]] | None = None,
    ) -> RunSummary:
        """Run until ``bags`` bags are final and acknowledged (or until `request_stop`).

        ``on_done`` runs after the last bag, while every server still answers (tests read the
        registers and the OPC UA nodes there)."""
        await self.measurer.start()  # first: a missing or corrupt model stops here, naming the file
        try:
            self.state_dir.mkdir(parents=True, exist_ok=True)
            await self.assemble()
        except BaseException:
            await self.measurer.aclose()
            raise
        plant_task: asyncio.Task[None] | None = None
        line_task: asyncio.Task[None] | None = None
        started = False
        loop = asyncio.get_running_loop()
        catch_stop_signals(loop, self._on_signal)
        try:
            self.plant.publish()  # the e-stop and guard are read before the supervisor's first poll
            plant_task = asyncio.ensure_future(self.plant.run())
            await self.hub.start()
            await self.station.start()
            started = True
            self.plc = LinePlc("127.0.0.1", self.modbus_port, station=self)
            await self.plc.start()
            line_task = asyncio.ensure_future(self._line(on_progress))
            await self._until_done(line_task)
            if on_done is not None and self.station.failure is None:
                await on_done()
        finally:
            release_stop_signals(loop)
            if line_task is not None:
                line_task.cancel()
                await asyncio.gather(line_task, return_exceptions=True)
            await self.observer.aclose()
            if hasattr(self, "plc"):
                await self.plc.aclose()
            summary_rows = self._rows() if started else []
            if started:
                await self.station.aclose()
            else:
                await self.rig.aclose()
                self.supervisor.close()
                await self.measurer.aclose()
            await self.hub.aclose()
            if plant_task is not None:
                plant_task.cancel()
                await asyncio.gather(plant_task, return_exceptions=True)
        # Read back what the run left in the journal (without recovering: a bag cut short by a
        # signal stays pending, for the next start to finalise and publish).
        db = JournalDb(self.state_dir / self.cfg.journal.file)
        try:
            journal_counts = db.counts()
            acked = {r.sequence for r in db.history() if r.acked}
        finally:
            db.close()
        rows = summary_rows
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

    def _on_signal(self) -> None:
        log.info("signal_received", action="stopping")
        self.stopped_by_signal = True
        self._stop.set()

    async def _until_done(self, line_task: asyncio.Task[None]) -> None:
        stop = asyncio.ensure_future(self._stop.wait())
        failed = asyncio.ensure_future(self.station.failed.wait())
        try:
            while True:
                done, _ = await asyncio.wait({stop, failed, line_task}, return_when=asyncio.FIRST_COMPLETED)
                if stop in done or failed in done:
                    return
                if line_task in done:
                    line_task.result()  # raises if the line failed
                    return
        finally:
            stop.cancel()
            failed.cancel()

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
                await self.clock.sleep(0.1)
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
                if truth_d is None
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
