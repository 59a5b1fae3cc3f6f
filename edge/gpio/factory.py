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


#: What to do when a factory's library is missing or unusable (the message names it).
INSTALL_HINTS: dict[str, str] = {
    "lgpio": (
        "install lgpio into the station's venv: sudo deploy/install.sh does it, or by hand "
        "`sudo apt-get install swig build-essential && sudo PYPI=1 /opt/edge/venv/bin/pip install "
        "'lgpio>=0.2.2,<0.3'` (Raspberry Pi OS's python3-lgpio is not visible inside the venv)"
    ),
    "rpigpio": "install RPi.GPIO into the station's venv: sudo /opt/edge/venv/bin/pip install RPi.GPIO",
}
NOT_A_PI = 'on a machine that is not a Pi, set [gpio] pin_factory = "mock", or run `edge run --sim`'


def make_pin_factory(name: str) -> PinFactory:
    """The gpiozero pin factory called ``name``, imported only when asked for (a laptop has no lgpio).

    Raises `GpioError` saying what is wrong and what to do: install the library, or use ``mock``."""
    target = PIN_FACTORIES.get(name)
    if target is None:
        raise GpioError(f"gpio.pin_factory {name!r} is not one of {', '.join(PIN_FACTORIES)}")
    hint = INSTALL_HINTS.get(name, "install its library into the station's venv")
    try:
        factory: PinFactory = load(target)()
    except ImportError as exc:
        raise GpioError(
            f"gpio.pin_factory {name!r} needs a library that is not installed ({exc}): {hint}; {NOT_A_PI}"
        ) from exc
    except AttributeError as exc:  # lgpio 0.0.0.2 on PyPI is an empty module that imports fine
        raise GpioError(
            f"gpio.pin_factory {name!r}: the installed library is not the real one ({exc}): {hint}"
        ) from exc
    except Exception as exc:  # e.g. lgpio present but no /dev/gpiochip: not a Pi
        raise GpioError(
            f"gpio.pin_factory {name!r} cannot start on this machine ({exc}): it needs /dev/gpiochip* "
            f"and the station's user in the gpio group; {NOT_A_PI}"
        ) from exc
    return factory
