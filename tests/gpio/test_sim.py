"""The simulated back-end: a MockFactory whose inputs are driven by what they mean, not by level."""

from __future__ import annotations

from gpiozero import DigitalInputDevice

from edge.gpio.factory import make_pin_factory
from edge.gpio.sim import set_input, sim_pin_factory


def test_a_pulled_up_input_is_active_when_driven_low() -> None:
    factory = sim_pin_factory()
    dev = DigitalInputDevice(5, pull_up=True, pin_factory=factory)
    set_input(factory, 5, active=True)
    assert dev.is_active and factory.pin(5).state is False
    set_input(factory, 5, active=False)
    assert not dev.is_active
    dev.close()
    factory.close()


def test_a_pulled_down_input_is_active_when_driven_high() -> None:
    factory = make_pin_factory("mock")
    dev = DigitalInputDevice("GPIO6", pull_up=False, pin_factory=factory)
    set_input(factory, "GPIO6", active=True, pull_up=False)
    assert dev.is_active and factory.pin("GPIO6").state is True
    dev.close()
    factory.close()
