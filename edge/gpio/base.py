"""Pin names, the pin-factory interface, and what each input means: no hardware, no gpiozero import
until a name has to be mapped to its BCM number."""

from __future__ import annotations

import functools
import re
from collections.abc import Iterable
from typing import Any, Literal

from edge.errors import FieldbusError
from edge.typing import PinFactory, PinName

__all__ = [
    "INPUT_MEANING",
    "GpioError",
    "InputName",
    "PinFactory",
    "PinName",
    "bcm_pin",
    "check_one_owner",
]


class GpioError(FieldbusError):
    """A pin factory or pin cannot be used (the [gpio] inputs are plant connections, so a
    `FieldbusError` too)."""


InputName = Literal["arrival", "estop_aux", "guard", "home"]

#: What "active" means for each input (for logs, docs and whoever wires the controller).
INPUT_MEANING: dict[str, str] = {
    "arrival": "photo-eye beam broken: a bag is in the station",
    "estop_aux": "safety relay energised: e-stop circuit healthy",
    "guard": "guard door closed",
    "home": "rail at its home switch",
}

_NUMBERED = re.compile(r"^(GPIO|BCM|BOARD|J8:)?0*(\d+)$")


@functools.cache
def _header() -> Any:
    """gpiozero's own description of the Pi's 40-pin header (no Pi needed: the mock's board)."""
    from gpiozero.pins.mock import MockFactory

    factory = MockFactory()
    try:
        return factory.board_info
    finally:
        factory.close()


def bcm_pin(pin: PinName) -> str:
    """A pin as gpiozero names it (17, "GPIO17", "BCM17", "BOARD11", "J8:11") in one spelling, so
    two keys naming the same wire are recognised; names gpiozero cannot map are compared as written.

    BCM numbers need no table, so gpiozero is imported only for a header (or other) name: a config
    that names its pins by number validates without loading it."""
    if isinstance(pin, int):
        return f"GPIO{pin}"
    text = pin.strip().upper()
    m = _NUMBERED.match(text)
    if m is not None and m[1] in (None, "GPIO", "BCM"):
        return f"GPIO{int(m[2])}"
    if m is not None:
        text = f"{m[1]}{int(m[2])}"
    from gpiozero.exc import PinInvalidPin

    try:
        return str(_header().to_gpio(text))
    except PinInvalidPin:
        return text


def check_one_owner(pins: Iterable[tuple[str, PinName]]) -> None:
    """Raise `ValueError` naming both config keys when two of ``(config key, pin)`` are one wire."""
    owners: dict[str, str] = {}
    for key, pin in pins:
        bcm = bcm_pin(pin)
        if bcm in owners:
            raise ValueError(
                f"pin {pin!r} is used by both {owners[bcm]} and {key}; each pin can have one "
                "owner (disable the [gpio] input with enabled = false, or move one to another pin)"
            )
        owners[bcm] = key
