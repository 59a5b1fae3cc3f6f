from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import pytest
from gpiozero.pins.mock import MockFactory

from edge.fieldbus.base import BagArrived, FieldbusError, FieldbusEvent, InputChanged
from edge.fieldbus.gpio import GpioInputs
from edge.gpio.config import GpioSection

pytestmark = pytest.mark.anyio


@pytest.fixture
def factory() -> MockFactory:
    return MockFactory()


@pytest.fixture
async def inputs(factory: MockFactory) -> AsyncIterator[tuple[GpioInputs, list[FieldbusEvent]]]:
    cfg = GpioSection.model_validate(
        {
            "pin_factory": "mock",
            "arrival": {"pin": "GPIO17", "pull": "none", "active_high": True, "debounce_s": 0.005},
            "guard": {"pin": "GPIO22", "pull": "up"},
            "home": {"pin": "GPIO23", "pull": "down", "debounce_s": 0},
            "estop_aux": None,
        }
    )
    events: list[FieldbusEvent] = []
    gpio = GpioInputs(cfg, pin_factory=factory)
    await gpio.start(events.append)
    yield gpio, events
    await gpio.aclose()


async def _settle() -> None:
    for _ in range(3):
        await asyncio.sleep(0)


async def test_photo_eye_edge_becomes_bag_arrived(
    inputs: tuple[GpioInputs, list[FieldbusEvent]], factory: MockFactory
) -> None:
    _, events = inputs
    pin = factory.pin("GPIO17")
    pin.drive_high()
    await _settle()
    pin.drive_low()
    await _settle()
    assert events == [
        InputChanged("arrival", True, "gpio"),
        BagArrived("gpio"),
        InputChanged("arrival", False, "gpio"),
    ]
    assert pin.bounce == 0.005


async def test_pull_up_input_is_active_low(
    inputs: tuple[GpioInputs, list[FieldbusEvent]], factory: MockFactory
) -> None:
    gpio, events = inputs
    assert gpio.is_active("guard") is False  # pulled up, switch open
    factory.pin("GPIO22").drive_low()
    await _settle()
    assert gpio.is_active("guard") is True
    assert events == [InputChanged("guard", True, "gpio")]
    assert factory.pin("GPIO23").bounce is None, "debounce 0 means none"


async def test_unconfigured_input_is_a_clear_error(inputs: tuple[GpioInputs, list[FieldbusEvent]]) -> None:
    gpio, _ = inputs
    with pytest.raises(FieldbusError, match=r"gpio input 'estop_aux' is not configured \(configured: "):
        gpio.is_active("estop_aux")


async def test_bad_pin_is_wrapped_with_input_name(factory: MockFactory) -> None:
    cfg = GpioSection.model_validate({"pin_factory": "mock", "arrival": {"pin": "GPIO99"}, "estop_aux": None,
                                     "guard": None, "home": None})  # fmt: skip
    with pytest.raises(FieldbusError, match=r"gpio\.arrival: cannot use pin GPIO99"):
        await GpioInputs(cfg, pin_factory=factory).start(lambda e: None)
