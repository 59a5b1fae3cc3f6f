"""The station on its real plant: `edge run --config FILE` (what the systemd unit starts).

The same `Station` as the simulated one (`edge.controller.sim_station`), assembled from config
instead of around a simulated plant:

* the gpiozero pin factory ``[gpio] pin_factory`` names, shared by the safety inputs, the stepper
  driver and the photo-eye/home inputs (one factory per process, as gpiozero expects);
* the safety supervisor reading each permissive from its ``[safety]`` source (GPIO pins, or the
  signals the PLC writes: heartbeat and conveyor state, registers 102..103);
* the rig on ``[motion] driver``; the camera on ``[camera] driver``;
* the fieldbus endpoints ``[modbus]``, ``[opcua]`` and ``[gpio]`` enable;
* the journal and the measurement worker, with the newest calibration files folded into the config.

Anything that cannot start (no camera, a pin in use, a corrupt detector model, a port taken) stops
the start-up with an error naming it, after closing what had opened: the station never runs half
assembled.  Under systemd (``Type=notify``) it reports READY=1 once every part is up, pets the
watchdog from the event loop while the controller is healthy, keeps STATUS= current, and reports
STOPPING=1 on SIGTERM before it parks and de-energises the rig and flushes the journal.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from edge.clock import Clock, MonotonicClock
from edge.config import StationConfig, fieldbus_settings
from edge.controller.journal import Journal
from edge.controller.measure import MeasureWorker
from edge.controller.station import Station, catch_stop_signals, release_stop_signals
from edge.errors import EdgeError
from edge.fieldbus.factory import build_hub
from edge.gpio.factory import make_pin_factory
from edge.log import get_logger
from edge.maintenance.sdnotify import SdNotifier, watchdog_interval_s, watchdog_loop
from edge.safety.signals import SignalTable

log = get_logger("hardware")

Closer = Callable[[], Awaitable[None]]


def hardware_config(
    cfg: StationConfig,
    *,
    modbus_port: int | None = None,
    opcua_port: int | None = None,
    state_dir: Path | None = None,
) -> StationConfig:
    """``cfg`` with the command line's overrides and the newest calibration files folded in."""
    from edge.config import apply_calibration

    update: dict[str, Any] = {}
    if modbus_port is not None:
        update["modbus"] = cfg.modbus.model_copy(update={"port": modbus_port})
    if opcua_port is not None:
        update["opcua"] = cfg.opcua.model_copy(update={"port": opcua_port})
    if state_dir is not None:
        update["station"] = cfg.station.model_copy(update={"state_dir": str(state_dir)})
    out = cfg.model_copy(update=update) if update else cfg
    return apply_calibration(out)


def _check_state_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EdgeError(f"station.state_dir {str(path)!r}: cannot create it ({exc.strerror})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise EdgeError(f"station.state_dir {str(path)!r}: not writable by this user")


class HardwareStation:
    """Assemble, run and tear down the station on its configured hardware."""

    def __init__(
        self,
        cfg: StationConfig,
        *,
        notifier: SdNotifier | None = None,
        pin_factory: Any = None,
        camera_parts: dict[str, Any] | None = None,
        clock: Clock | None = None,
    ) -> None:
        """``pin_factory`` and ``camera_parts`` (e.g. ``{"rs": fake_pyrealsense2}``) replace the
        hardware libraries in tests; a real station passes neither."""
        self.cfg = cfg
        self.notifier = notifier if notifier is not None else SdNotifier()
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self._pin_factory = pin_factory
        self._camera_parts = camera_parts or {}
        self.signals = SignalTable()
        self._closers: list[tuple[str, Closer]] = []
        self._stop = asyncio.Event()
        self.station: Station | None = None
        self.stopped_by_signal = False

    @property
    def state_dir(self) -> Path:
        return Path(self.cfg.station.state_dir)

    def request_stop(self) -> None:
        self._stop.set()

    # -- assembly -----------------------------------------------------------------------------------

    def _opened(self, what: str, closer: Closer) -> None:
        self._closers.append((what, closer))

    async def _close_opened(self) -> None:
        """Close what the assembly opened, newest first; every part gets its close."""
        while self._closers:
            what, closer = self._closers.pop()
            try:
                await closer()
            except Exception as exc:
                log.error("close_failed", part=what, error=f"{type(exc).__name__}: {exc}")

    async def assemble(self) -> Station:
        """Open every part (see the module docstring); on any failure close them all and raise."""
        from edge.motion.drivers import open_rig
        from edge.safety import build_supervisor
        from edge.vision.camera import open_configured_camera

        cfg = self.cfg
        try:
            _check_state_dir(self.state_dir)
            # The worker first: a missing or corrupt detector model fails here, naming the file, before
            # any pin or port is opened (and it is loaded only in the worker, not in this process too).
            measurer = MeasureWorker(cfg, cfg.cycle.measure_worker)
            await measurer.start()
            self._opened("measurement worker", measurer.aclose)
            pins = self._pin_factory
            if pins is None:
                pins = make_pin_factory(cfg.gpio.pin_factory)
                if hasattr(pins, "close"):
                    self._opened("gpio pin factory", _sync_closer(pins.close))
            supervisor = build_supervisor(
                cfg.safety, clock=self.clock, signals=self.signals, pin_factory=pins
            )
            self._opened("safety supervisor", _sync_closer(supervisor.close))
            rig = await open_rig(cfg.motion, clock=self.clock, gate=supervisor, pin_factory=pins)
            self._opened("rig", rig.aclose)
            supervisor.attach(rig)
            rail = rig.rail
            camera = await open_configured_camera(
                cfg.camera, angle_deg=lambda: rail.position_deg, **self._camera_parts
            )
            self._opened("camera", camera.aclose)
            hub = build_hub(fieldbus_settings(cfg), sim=False, pin_factory=pins)
            station = Station(
                cfg,
                clock=self.clock,
                fieldbus=hub,
                rig=rig,
                supervisor=supervisor,
                signals=self.signals,
                camera=camera,
                journal=Journal(self.state_dir / cfg.journal.file),
                measurer=measurer,
            )
            # From here the station owns rig, supervisor, camera, journal and worker (Station.aclose).
            self._closers = [c for c in self._closers if c[0] == "gpio pin factory"]
            self._opened("station", station.aclose)
            await hub.start()
            self._opened("fieldbus", hub.aclose)
            await station.start()
        except BaseException:
            await self._close_opened()
            raise
        self._closers = [c for c in self._closers if c[0] != "station"]
        self.station = station
        return station

    # -- running ------------------------------------------------------------------------------------

    async def run(self, *, on_started: Callable[[Station], Awaitable[None]] | None = None) -> None:
        """Run until SIGTERM/SIGINT (or `request_stop`, or an internal failure, which is raised)."""
        loop = asyncio.get_running_loop()
        catch_stop_signals(loop, self._on_signal)
        tasks: list[asyncio.Task[None]] = []
        try:
            self.notifier.status("starting: opening rig, camera and fieldbus")
            station = await self.assemble()
            self.notifier.ready(self._status_text(station))
            log.info("station_ready", modbus=self.cfg.modbus.mode, opcua=self.cfg.opcua.enabled)
            interval = watchdog_interval_s()
            if interval is not None:
                tasks.append(
                    asyncio.ensure_future(
                        watchdog_loop(self.notifier, interval, lambda: station.failure is None)
                    )
                )
            tasks.append(asyncio.ensure_future(self._status_loop(station)))
            if on_started is not None:
                await on_started(station)
            await self._until_stopped(station)
        finally:
            release_stop_signals(loop)
            self.notifier.stopping("stopping: parking the rig, flushing the journal")
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if self.station is not None:
                await self.station.aclose()
            await self._close_opened()
        if self.station is not None and self.station.failure is not None:
            raise EdgeError(f"the station stopped on an internal failure: {self.station.failure}")

    def _on_signal(self) -> None:
        log.info("signal_received", action="stopping")
        self.stopped_by_signal = True
        self._stop.set()

    async def _until_stopped(self, station: Station) -> None:
        stop = asyncio.ensure_future(self._stop.wait())
        failed = asyncio.ensure_future(station.failed.wait())
        try:
            await asyncio.wait({stop, failed}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
            failed.cancel()

    @staticmethod
    def _status_text(station: Station) -> str:
        st = station.status()
        c = st.get("counters", {})
        return (
            f"{st.get('state', '?')}, mode {st.get('unit_mode', '?')}; bags {c.get('arrived', 0)} "
            f"(ok {c.get('ok', 0)}, rejected {c.get('rejected', 0)}, failed {c.get('failed', 0)})"
        )

    async def _status_loop(self, station: Station, period_s: float = 1.0) -> None:
        """Keep systemd's STATUS= line (``systemctl status edge``) current."""
        last = ""
        while True:
            text = self._status_text(station)
            if text != last:
                self.notifier.status(text)
                last = text
            await asyncio.sleep(period_s)


def _sync_closer(fn: Callable[[], object]) -> Closer:
    async def close() -> None:
        fn()

    return close
