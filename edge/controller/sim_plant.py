"""The simulated plant's actors around the station (`edge.controller.sim_station`): the warehouse
PLC and its operator (`LinePlc`), the conveyor bringing random bags (`SimulatedConveyor`), the rig's
unknown mechanical angle error (`RigAngleError`), and the plant's writes into the signal table.

When the station is out of Production (a technician put it in Maintenance or Manual), the line
does what a warehouse line does: the conveyor belongs to the PLC, not to the station, so it keeps
running, bags pass the station unmeasured (`LinePlc.pass_bag`), and the panel operator leaves the
station's PackML commands to the technician.  A jog practised on the sim therefore meets the
conveyor as it would on site: refused while the belt runs, fault 103 if the belt starts mid-move.

None of them is a driver: the station reaches the plant through its own rooms' ``sim`` drivers
(motion, camera, pins) and the fieldbus, exactly as it reaches a real one.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge.clock import Clock, hold_time
from edge.config import StationConfig
from edge.fieldbus.registers import BY_NAME
from edge.fieldbus.sim import SimulatedPlc, whole_request
from edge.log import get_logger
from edge.packml import Command, State, UnitMode
from edge.safety.signals import SignalTable, SignalValue
from edge.safety.sim import SimulatedPlantIO
from edge.vision.sim import PreparedScene, SceneSpec, random_scene, scene_truth

log = get_logger("sim")


class PlantSignals:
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

    def __init__(self, cfg: StationConfig, seed: int, clock: Clock) -> None:
        self._cfg = cfg
        self._clock = clock  # held still while a bag's truth is meshed (real time, not the line's)
        self._rng = np.random.default_rng(seed)
        self.at_station: SimBag | None = None
        self.delivered = 0

    def prepared(self) -> PreparedScene | None:
        return self.at_station.prepared if self.at_station is not None else None

    async def next_bag(self) -> SimBag:
        """Place the next random bag at the station: its truth measured in a thread (meshing the bag
        takes a few ms), its ray-casting scene built where the camera renders it.

        On a virtual clock time stands still meanwhile: the meshing is the simulator's cost, and
        without the hold the line's virtual timeline would depend on how fast this machine meshes
        (and with it the bag's arrival, the encoder's readings and so every later capture)."""
        bag = self.place_next()
        await self.measure_truth(bag)
        return bag

    async def measure_truth(self, bag: SimBag) -> None:
        """Fill ``bag``'s truth, meshed in a thread, time held still meanwhile (`next_bag`)."""
        with hold_time(self._clock):
            bag.truth.update(await asyncio.to_thread(scene_truth, bag.spec))

    def place_next(self) -> SimBag:
        """The next random bag at the station at once, its truth still empty (`next_bag` fills it;
        an external PLC's arrival places the bag before the camera's first view, and fills it after)."""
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
        self.delivered += 1
        bag = SimBag(self.delivered, spec, PreparedScene(spec, build=False), {"cut": cut})
        self.at_station = bag
        return bag


class LinePlc(SimulatedPlc):
    """The warehouse PLC and its operator (see the module docstring)."""

    def __init__(
        self, host: str, port: int, *, cfg: StationConfig, clock: Clock, plant: SimulatedPlantIO
    ) -> None:
        super().__init__(
            host,
            port,
            word_order=cfg.modbus.word_order,
            poll_interval_s=cfg.sim.plc_poll_s,
            sleep=clock.sleep,
            conveyor_running=lambda: plant.conveyor_running,
            hold=lambda: hold_time(clock),
        )
        self.clock = clock
        self.plant = plant
        self.operator_delay_s = cfg.sim.operator_delay_s
        self.online = True
        self.state = State.STOPPED
        self.unit_mode = UnitMode.PRODUCTION
        self.status_bits = 0
        self._last_command: tuple[State, float] | None = None
        self._closing = False
        # Held through each scan: going offline waits for the scan's requests to be answered, so a
        # planned outage never leaves one of ours unanswered (pymodbus logs that as an error, with a
        # dump of its frames); the station sees the same dropped connection either way.
        self._scan = asyncio.Lock()
        # Set at the end of each turn of the scan loop (a scan, or a turn offline): the line's logic
        # runs after the scan, on what it read, as in the PLC's own program cycle (`next_scan`).
        self._scanned = asyncio.Event()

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
                failed: str | None = None
                async with self._scan:
                    failed = await self._scan_once() if self.online else None
                if failed is not None:
                    # Dropped (idle timeout, restart): reconnect with back-off, not a full-speed loop.
                    self._scan_ended()
                    await self.reconnect(failed)
                    continue
            self._scan_ended()
            await self._sleep(self.poll_interval_s)

    def _scan_ended(self) -> None:
        done, self._scanned = self._scanned, asyncio.Event()
        done.set()

    async def next_scan(self) -> None:
        """Return after the scan loop's next turn.  The line waits on it rather than on a sleep of
        its own: two tasks woken at one virtual instant run in an order the machine's speed can
        change (a scan's requests are real round trips), and the line would then see the station's
        state one scan earlier or later from one run to the next."""
        await self._scanned.wait()

    async def _scan_once(self) -> str | None:
        """One scan: the result block, the state, the operator; what failed, or None."""
        failed: str | None = None
        with hold_time(self.clock):
            try:
                await self.poll_once()
                # Whole, as every request of the scan: cancelled on the wire at the end of a run,
                # its reply would arrive unasked and pymodbus log it as an error.
                rr = await whole_request(self._client.read_holding_registers(0, count=4))
                if not rr.isError():
                    self.state = State(rr.registers[BY_NAME["packml_state"].address])
                    self.unit_mode = UnitMode(rr.registers[BY_NAME["unit_mode"].address])
                    self.status_bits = rr.registers[BY_NAME["status_bits"].address]
                await self._operate()
            except Exception as exc:  # pymodbus raises its own types for a dropped link
                failed = f"{type(exc).__name__}: {exc}"
        return failed

    def bit(self, bit: int) -> bool:
        return bool(self.status_bits >> bit & 1)

    async def _operate(self) -> None:
        """The operator at the panel: bring the station to Execute, recover it after a fault; never
        while a technician has it out of Production."""
        if self.unit_mode is not UnitMode.PRODUCTION:
            self._last_command = None
            return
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
            plant = self.plant
            if self._last_command is None or self._last_command[0] is not State.ABORTED:
                self._last_command = (State.ABORTED, now)  # the operator walks over...
                return
            if now - self._last_command[1] < self.operator_delay_s:
                return
            if not plant.estop_healthy:
                plant.estop_healthy = True
                log.info("sim_operator", action="e-stop released")
                self._last_command = (State.ABORTED, now - self.operator_delay_s + 0.5)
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

    async def pass_bag(self, conveyor: SimulatedConveyor, transport_s: float, gap_s: float) -> None:
        """Out of Production, the line runs on: the next bag is carried through the station
        (``transport_s``) and off, unmeasured; the belt rests ``gap_s`` before the next one
        (`[sim] maintenance_gap_s`: a technician's move must fit in it, as on site)."""
        log.debug("sim_line_passing", unit_mode=self.unit_mode.name, why="station out of Production")
        self.plant.conveyor_running = True
        conveyor.at_station = None
        await conveyor.next_bag()
        await self.clock.sleep(transport_s)
        self.plant.conveyor_running = False
        await self.clock.sleep(gap_s)

    async def go_offline(self, seconds: float) -> None:
        """The PLC drops off the network (cable, switch, PLC in STOP) and comes back."""
        log.warning("sim_plc_offline", seconds=seconds)
        self.online = False  # no new scan starts; the one under way finishes first
        async with self._scan:
            if self._client is not None:
                self._client.close()
        await self.clock.sleep(seconds)
        ok = await self.connect()  # a new client, its connect holding virtual time (`hold`)
        log.info("sim_plc_online", connected=ok)
        self.online = True

    async def trigger_bag(self) -> None:
        with hold_time(self.clock):
            await self.trigger()
