"""The simulated GPIO back-end: gpiozero's ``MockFactory``, and helpers that drive its pins like wires.

gpiozero ships its mocks as a product; so does this room.  A test or the simulated plant opens the
factory by name (``[gpio] pin_factory = "mock"``) and then closes a switch or breaks a beam with
`set_input`, which knows that a pulled-up input is active when driven low.
"""

from __future__ import annotations

from gpiozero.pins.mock import MockFactory

from edge.typing import PinFactory, PinName

__all__ = ["set_input", "sim_pin_factory"]


def sim_pin_factory() -> PinFactory:
    """A fresh simulated pin factory, what the ``mock`` entry of `PIN_FACTORIES` opens (every pin
    starts low, nothing reserved)."""
    factory: PinFactory = MockFactory()
    return factory


def set_input(factory: PinFactory, pin: PinName, *, active: bool, pull_up: bool = True) -> None:
    """Drive a mock input so the device on it reads ``active``: a pulled-up input (a switch closing
    to ground) is active when low, a pulled-down one when high."""
    level_high = active != pull_up
    mock = factory.pin(pin)
    if level_high:
        mock.drive_high()
    else:
        mock.drive_low()
