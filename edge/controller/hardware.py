"""The station on its real plant: `edge run --config FILE` (what the systemd unit starts).

The same `Station` and the same assembly (`edge.controller.assembly.assemble`) as the simulated
one (`edge.controller.sim_station`), around the real plant (`HardwarePlant`) instead of the
simulated one:

* the gpiozero pin factory ``[gpio] pin_factory`` names, shared by the safety inputs, the stepper
  driver and the photo-eye/home inputs (one factory per process, as gpiozero expects);
* the safety supervisor reading each permissive from its ``[safety]`` source (GPIO pins, or the
  signals the PLC writes: heartbeat and conveyor state, registers 102..103);
* the rig on ``[motion] driver``; the camera on ``[camera] driver``;
* the fieldbus endpoints ``[modbus]``, ``[opcua]`` and ``[gpio]`` enable;
* the journal and the measurement worker, with the newest calibration files folded into the config
  (as on the simulated station).

Anything that cannot start (no camera, a pin in use, a corrupt detector model, a port taken) stops
the start-up with an error naming it, after closing what had opened: the station never runs half
assembled.  Under systemd (``Type=notify``) it reports READY=1 once every part is up, pets the
watchdog from the event loop while the controller is healthy, keeps STATUS= current, and reports
STOPPING=1 on SIGTERM before it parks and de-energises the rig and flushes the journal.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from edge.clock import Clock, MonotonicClock
from edge.config import StationConfig
from edge.controller.assembly import HardwarePlant, StopSignals, assemble
from edge.controller.station import Station
from edge.errors import EdgeError
from edge.log import get_logger
from edge.maintenance.sdnotify import SdNotifier, watchdog_interval_s, watchdog_loop
from edge.safety.signals import SignalTable

log = get_logger("hardware")


def hardware_config(
    cfg: StationConfig,
    *,
    modbus_port: int | None = None,
    opcua_port: int | None = None,
    state_dir: Path | None = None,
) -> StationConfig:
    """``cfg`` with the command line's overrides folded in (the assembly folds in calibration)."""
    update: dict[str, Any] = {}
    if modbus_port is not None:
        update["modbus"] = cfg.modbus.model_copy(update={"port": modbus_port})
    if opcua_port is not None:
        update["opcua"] = cfg.opcua.model_copy(update={"port": opcua_port})
    if state_dir is not None:
        update["station"] = cfg.station.model_copy(update={"state_dir": str(state_dir)})
    return cfg.model_copy(update=update) if update else cfg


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
        self.plant = HardwarePlant(
            clock if clock is not None else MonotonicClock(),
            pin_factory=pin_factory,
            camera_options=dict(camera_parts or {}),
        )
        self._stop = StopSignals()
        self._parts = contextlib.AsyncExitStack()
        self.station: Station | None = None

    @property
    def clock(self) -> Clock:
        return self.plant.clock

    @property
    def signals(self) -> SignalTable:
        return self.plant.signals

    @property
    def state_dir(self) -> Path:
        return Path(self.cfg.station.state_dir)

    @property
    def stopped_by_signal(self) -> bool:
        return self._stop.by_signal

    def request_stop(self) -> None:
        self._stop.request()

    async def assemble(self) -> Station:
        """Open and start every part (see the module docstring); on any failure close them all and
        raise.  `aclose` closes what this opened."""
        try:
            parts = await self._parts.enter_async_context(assemble(self.cfg, self.plant))
            await parts.start()
        except BaseException:
            await self.aclose()
            raise
        self.station = parts.station
        return parts.station

    async def aclose(self) -> None:
        """Close what `assemble` opened, newest first (the station parks and de-energises the rig)."""
        await self._parts.aclose()

    # -- running ------------------------------------------------------------------------------------

    async def run(self, *, on_started: Callable[[Station], Awaitable[None]] | None = None) -> None:
        """Run until SIGTERM/SIGINT (or `request_stop`, or an internal failure, which is raised)."""
        self._stop.catch()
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
            await self._stop.until_stopped(station)
        finally:
            self._stop.release()
            self.notifier.stopping("stopping: parking the rig, flushing the journal")
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await self.aclose()
        if self.station is not None and self.station.failure is not None:
            raise EdgeError(f"the station stopped on an internal failure: {self.station.failure}")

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
