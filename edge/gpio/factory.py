"""The gpiozero pin factories by name: ``[gpio] pin_factory`` picks one, imported only when chosen
(a laptop has no lgpio; the simulated station uses ``mock``)."""

from __future__ import annotations

from edge.gpio.base import GpioError, PinFactory
from edge.registry import load

#: name -> "module:class" of the gpiozero factory; ``mock`` is the simulated back-end (`edge.gpio.sim`).
PIN_FACTORIES: dict[str, str] = {
    "mock": "edge.gpio.sim:sim_pin_factory",
    "lgpio": "gpiozero.pins.lgpio:LGPIOFactory",  # the Raspberry Pi 4/5
    "rpigpio": "gpiozero.pins.rpigpio:RPiGPIOFactory",
}


def make_pin_factory(name: str) -> PinFactory:
    """The gpiozero pin factory called ``name``, imported only when asked for (a laptop has no lgpio)."""
    target = PIN_FACTORIES.get(name)
    if target is None:
        raise GpioError(f"gpio.pin_factory {name!r} is not one of {', '.join(PIN_FACTORIES)}")
    try:
        factory: PinFactory = load(target)()
    except ImportError as exc:
        raise GpioError(f"gpio.pin_factory {name!r} needs a library that is not installed: {exc}") from exc
    except Exception as exc:  # e.g. lgpio present but no /dev/gpiochip: not a Pi
        raise GpioError(f"gpio.pin_factory {name!r} cannot start on this machine: {exc}") from exc
    return factory
