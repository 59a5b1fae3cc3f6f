"""One assembly for every station: `assemble(cfg, plant)` opens the parts ``cfg`` names, in order, on
one `contextlib.AsyncExitStack`, and closes whatever it opened in reverse, on failure or on exit.

In order:

1. the newest calibration files in the state directory folded into the config
   (`edge.config.apply_calibration`), on the simulated station as on a real one;
2. the measurement worker, first of the parts: a missing or corrupt detector model fails here,
   naming the file, before anything is created on disk or any pin or port is opened;
3. the state directory (created, and writable by this user, or an error naming it);
4. the gpiozero pin factory ``[gpio] pin_factory`` names (unless the plant injects one), shared by
   the safety inputs, the stepper driver and the fieldbus inputs;
5. the safety supervisor (``[safety]``); 6. the rig (``[motion] driver``, `open_rig`); 7. the
   camera (``[camera] driver``, `open_configured_camera`, given what the plant injects);
8. the fieldbus hub (``[modbus]``, ``[opcua]``, ``[gpio]``); 9. the journal, and the Sparkplug edge
node over it when ``[sparkplug]`` is on (`edge.controller.fleet_link`); 10. the `Station`.

`Assembly.start` then starts the hub and the station.  The simulator is no second path: it is
``driver = "sim"`` in every hardware room (motion, camera; ``pin_factory = "mock"``) and a `Plant`
that brings the simulated PLC and conveyor (`edge.controller.sim_station`); the real plant is
`HardwarePlant`.  The `Station` closes the parts it was given (rig, supervisor, camera, journal,
worker) and each of those closes is safe to call twice, so the stack closing them again after it
is a no-op, and a real close if the station's own close failed part-way.

`StopSignals` is the one SIGINT/SIGTERM handling both `edge run` and `edge run --sim` use.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import os
import signal
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from edge.clock import Clock, ClockSync, hold_time, system_clock_sync
from edge.config import StationConfig, apply_calibration, fieldbus_settings
from edge.controller.cycle import StationObserver
from edge.controller.fleet_link import build_fleet_node
from edge.controller.heap import freeze_startup_heap
from edge.controller.journal import Journal
from edge.controller.measure import MeasureWorker
from edge.controller.station import Station
from edge.errors import EdgeError
from edge.fieldbus.base import FieldbusHub
from edge.fieldbus.factory import build_hub
from edge.gpio.factory import make_pin_factory
from edge.log import get_logger
from edge.motion.drivers import open_rig
from edge.motion.rig import Rig
from edge.safety import build_supervisor
from edge.safety.signals import SignalTable
from edge.typing import PinFactory
from edge.vision.camera import open_configured_camera

log = get_logger("assembly")

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Plant(Protocol):
    """What a station is assembled around: the real plant (`HardwarePlant`) or the simulated one
    (`edge.controller.sim_station.SimulatedStation`)."""

    @property
    def clock(self) -> Clock:
        """The time everything waits on (virtual on a scaled simulation)."""
        ...

    @property
    def signals(self) -> SignalTable:
        """The signal table the fieldbus and the plant write and the safety supervisor reads."""
        ...

    @property
    def simulated(self) -> bool:
        """The fieldbus endpoints run in their simulated-station mode (e.g. OPC UA auto-trust)."""
        ...

    @property
    def clock_sync(self) -> ClockSync:
        """Whether the station's wall clock is synchronised, for the results' timestamps: the
        kernel's on a real station (`edge.clock.system_clock_sync`)."""
        ...

    @property
    def pin_factory(self) -> PinFactory | None:
        """An injected pin factory (a test's MockFactory), or None: the assembly opens the one
        ``[gpio] pin_factory`` names, and closes it."""
        ...

    @property
    def observer(self) -> StationObserver | None:
        """The simulated plant's hooks into the cycle; a real plant has none."""
        ...

    def camera_parts(self, rig: Rig) -> dict[str, Any]:
        """Keyword options the camera opener gets besides the config's (a fake ``rs``, or the
        simulated plant's ``scene`` and ``clock``), once the rig they may read is open."""
        ...


@dataclass
class HardwarePlant:
    """The real plant: nothing simulated; tests may inject a pin factory and camera parts."""

    clock: Clock
    signals: SignalTable = field(default_factory=SignalTable)
    pin_factory: PinFactory | None = None
    camera_options: dict[str, Any] = field(default_factory=dict)
    simulated: bool = False
    observer: StationObserver | None = None
    clock_sync: ClockSync = field(default_factory=system_clock_sync)

    def camera_parts(self, rig: Rig) -> dict[str, Any]:
        return dict(self.camera_options)


@dataclass(frozen=True)
class Assembly:
    """The open station and the parts its runner reads."""

    cfg: StationConfig
    """The config the station runs on: calibration folded in."""
    station: Station
    hub: FieldbusHub

    async def start(self) -> None:
        """Start the fieldbus, then the station (a failure here unwinds the whole assembly); then
        freeze the start-up heap, so that no full collection walks it while the station serves."""
        await self.hub.start()
        await self.station.start()
        freeze_startup_heap()


PROBE_NAME = ".edge-write-probe"


def probe_write(directory: Path) -> None:
    """Create and remove an empty file in ``directory``: the first write, so that a read-only file
    system (or an immutable directory) shows as such whoever runs the station (root included)."""
    probe = directory / PROBE_NAME
    fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.close(fd)
    probe.unlink()


def check_state_dir(path: Path, *, probe: Callable[[Path], None] = probe_write) -> None:
    """Create ``path`` if needed, and write in it and in each directory already in it (the journal,
    the OPC UA certificates, captures): `EdgeError` naming the directory and why it cannot be."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EdgeError(f"station.state_dir {str(path)!r}: cannot create it ({exc.strerror})") from None
    try:
        subdirs = sorted(p for p in path.iterdir() if p.is_dir() and not p.is_symlink())
    except OSError as exc:
        raise EdgeError(f"station.state_dir {str(path)!r}: cannot list it ({exc.strerror})") from None
    for directory in (path, *subdirs):
        where = "it" if directory == path else f"{directory.name}/ in it"
        try:
            probe(directory)
        except OSError as exc:
            raise EdgeError(
                f"station.state_dir {str(path)!r}: cannot write in {where} ({exc.strerror or exc})"
            ) from None


@contextlib.asynccontextmanager
async def assemble(cfg: StationConfig, plant: Plant) -> AsyncIterator[Assembly]:
    """Open the station ``cfg`` describes around ``plant`` (see the module docstring); not started."""
    state_dir = Path(cfg.station.state_dir)
    cfg = apply_calibration(cfg)
    clock = plant.clock
    async with contextlib.AsyncExitStack() as stack:
        stack.callback(gc.unfreeze)  # last: what `Assembly.start` froze is collectable again
        measurer = MeasureWorker(cfg, cfg.cycle.measure_worker)
        await measurer.start()
        stack.push_async_callback(measurer.aclose)
        check_state_dir(state_dir)
        pins = plant.pin_factory
        if pins is None:
            pins = make_pin_factory(cfg.gpio.pin_factory)
            stack.callback(pins.close)
        supervisor = build_supervisor(cfg.safety, clock=clock, signals=plant.signals, pin_factory=pins)
        stack.callback(supervisor.close)
        rig = await open_rig(cfg.motion, clock=clock, gate=supervisor, pin_factory=pins)
        stack.push_async_callback(rig.aclose)
        supervisor.attach(rig)
        rail = rig.rail
        camera = await open_configured_camera(
            cfg.camera, angle_deg=lambda: rail.position_deg, **plant.camera_parts(rig)
        )
        stack.push_async_callback(camera.aclose)
        hub = build_hub(
            fieldbus_settings(cfg),
            sim=plant.simulated,
            pin_factory=pins,
            clock_sync=plant.clock_sync,
            clock=clock,
        )
        stack.push_async_callback(hub.aclose)  # closes only the endpoints that started
        journal = Journal(state_dir / cfg.journal.file, plant.clock_sync, hold=lambda: hold_time(clock))
        stack.push_async_callback(journal.aclose)
        fleet = build_fleet_node(cfg, journal)
        station = Station(
            cfg,
            clock=clock,
            fieldbus=hub,
            rig=rig,
            supervisor=supervisor,
            signals=plant.signals,
            camera=camera,
            journal=journal,
            measurer=measurer,
            observer=plant.observer,
            fleet=fleet,
        )
        stack.push_async_callback(station.aclose)  # first to close: it parks the rig, flushes the journal
        yield Assembly(cfg, station, hub)


class StopSignals:
    """How a run ends: SIGINT/SIGTERM (while caught) or `request`; one handling for every runner."""

    def __init__(self) -> None:
        self._event = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.by_signal = False
        """Whether a signal (not `request`) ended the run."""

    def request(self) -> None:
        """Stop the run (as a signal would, without counting as one)."""
        self._event.set()

    def catch(self) -> None:
        """SIGINT/SIGTERM stop the run from now on (where the loop can handle signals at all)."""
        self._loop = asyncio.get_running_loop()
        for sig in STOP_SIGNALS:
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                self._loop.add_signal_handler(sig, self._on_signal)

    def release(self) -> None:
        """Give the signals back (a second Ctrl-C during shutdown interrupts it)."""
        loop, self._loop = self._loop, None
        if loop is None:
            return
        for sig in STOP_SIGNALS:
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)

    def _on_signal(self) -> None:
        log.info("signal_received", action="stopping")
        self.by_signal = True
        self._event.set()

    async def until_stopped(self, station: Station, *work: asyncio.Future[Any]) -> None:
        """Wait for a stop, the station's internal failure, or the end of any of ``work`` (whose
        failure is raised here)."""
        stop = asyncio.ensure_future(self._event.wait())
        failed = asyncio.ensure_future(station.failed.wait())
        try:
            done, _ = await asyncio.wait({stop, failed, *work}, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                if task in work:
                    task.result()
        finally:
            stop.cancel()
            failed.cancel()
