"""Digital inputs wired to the Pi: arrival photo-eye, e-stop relay aux contact, guard switch, home switch.

Each is a gpiozero `DigitalInputDevice` on an injected pin factory (lgpio on a Pi, `MockFactory` in
sim and tests).  gpiozero calls back from its own thread on real hardware, so edges are handed to the
event loop with `call_soon_threadsafe`.  These inputs feed the controller's permissives; they are not
a safety function (the e-stop relay is).
"""

from __future__ import annotations

import asyncio
from typing import Any

from edge.fieldbus.base import BagArrived, EventSink, FieldbusError, InputChanged, Result, StationStatus
from edge.gpio.base import INPUT_MEANING, PinFactory
from edge.gpio.config import GpioInputSection, GpioSection
from edge.gpio.factory import make_pin_factory
from edge.log import get_logger

log = get_logger("fieldbus.gpio")


class GpioInputs:
    """A `FieldbusEndpoint` that only listens: the inputs become events; results and status are not
    shown on GPIO (there are no outputs here)."""

    name = "gpio"

    def __init__(self, cfg: GpioSection, *, pin_factory: PinFactory | None = None) -> None:
        self.cfg = cfg
        self._factory = pin_factory
        self._devices: dict[str, Any] = {}
        self._sink: EventSink | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    def __repr__(self) -> str:
        states = ", ".join(f"{n}={'on' if d.is_active else 'off'}" for n, d in self._devices.items())
        return f"<GpioInputs {states or 'closed'}>"

    def configured(self) -> dict[str, GpioInputSection]:
        return self.cfg.wired()

    async def start(self, sink: EventSink) -> None:
        from gpiozero import DigitalInputDevice, GPIOZeroError

        self._sink = sink
        self._loop = asyncio.get_running_loop()
        factory = self._factory if self._factory is not None else make_pin_factory(self.cfg.pin_factory)
        for name, spec in self.configured().items():
            pull_up = {"up": True, "down": False, "none": None}[spec.pull]
            try:
                dev = DigitalInputDevice(
                    spec.pin,
                    pull_up=pull_up,
                    active_state=spec.active_high if spec.pull == "none" else None,
                    bounce_time=spec.debounce_s or None,
                    pin_factory=factory,
                )
            except GPIOZeroError as exc:
                await self.aclose()
                raise FieldbusError(f"gpio.{name}: cannot use pin {spec.pin}: {exc}") from exc
            dev.when_activated = self._callback(name, True)
            dev.when_deactivated = self._callback(name, False)
            self._devices[name] = dev
            log.info("gpio_input_ready", input=name, pin=spec.pin, active=dev.is_active)

    def _callback(self, name: str, active: bool) -> Any:
        def fire() -> None:
            assert self._loop is not None
            self._loop.call_soon_threadsafe(self._changed, name, active)

        return fire

    def _changed(self, name: str, active: bool) -> None:
        log.info("gpio_input_changed", input=name, active=active, meaning=INPUT_MEANING[name])
        if self._sink is None:
            return
        self._sink(InputChanged(name, active, "gpio"))
        if name == "arrival" and active:
            self._sink(BagArrived("gpio"))

    def is_active(self, name: str) -> bool:
        """The input's current level; unknown names are a clear error."""
        try:
            return bool(self._devices[name].is_active)
        except KeyError:
            known = ", ".join(self._devices) or "none"
            raise FieldbusError(f"gpio input {name!r} is not configured (configured: {known})") from None

    async def show_result(self, result: Result) -> None:
        return None

    async def show_status(self, status: StationStatus) -> None:
        return None

    async def aclose(self) -> None:
        while self._devices:
            name, dev = self._devices.popitem()
            dev.close()
            log.info("gpio_input_closed", input=name)
