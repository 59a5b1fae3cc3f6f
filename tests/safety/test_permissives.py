"""Permissive sources: GPIO on gpiozero's MockFactory, fieldbus signals, the heartbeat."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
from gpiozero.pins.mock import MockFactory

from edge.clock import VirtualClock
from edge.config import config_from_dict
from edge.errors import ConfigError
from edge.safety import build_supervisor
from edge.safety.interlock import Permissive, Reading
from edge.safety.permissives import GpioPermissive, HeartbeatPermissive, SignalPermissive
from edge.safety.signals import SignalError, SignalTable


@pytest.fixture
def factory() -> Iterator[MockFactory]:
    f = MockFactory()
    yield f
    f.close()


def test_gpio_permissive_follows_the_input(factory: MockFactory) -> None:
    guard = GpioPermissive("safety.guard_closed", 24, pin_factory=factory, pull_up=True)
    pin = factory.pin(24)
    assert guard.read(0.0) == Reading(False, "input 24 is inactive")  # pulled up: switch open
    pin.drive_low()  # the guard switch closes to ground
    assert guard.read(0.0) == Reading(True, "input 24 is active")
    guard.close()


def test_gpio_permissive_can_hold_when_inactive(factory: MockFactory) -> None:
    src = GpioPermissive("x", "GPIO5", pin_factory=factory, pull_up=False, holds_when_active=False)
    assert src.read(0.0).holds
    factory.pin(5).drive_high()
    assert not src.read(0.0).holds


def test_gpio_permissive_on_a_bad_pin_is_a_config_error(factory: MockFactory) -> None:
    with pytest.raises(ConfigError, match=r"^safety.guard_closed: cannot open input pin 'GPIO99'"):
        GpioPermissive("safety.guard_closed", "GPIO99", pin_factory=factory)


def test_signal_permissive_needs_a_fresh_value() -> None:
    table = SignalTable()
    conveyor = SignalPermissive("c", table, "plc.conveyor_running", holds_when=False, max_age_s=0.5)
    assert conveyor.read(0.0) == Reading(False, "signal plc.conveyor_running has never been received")
    table.set("plc.conveyor_running", False, now_s=10.0)
    assert conveyor.read(10.2) == Reading(True, "signal plc.conveyor_running = False")
    assert conveyor.read(10.8) == Reading(False, "signal plc.conveyor_running is 0.80 s old (limit 0.5 s)")
    table.set("plc.conveyor_running", 1, now_s=11.0)
    assert conveyor.read(11.0) == Reading(False, "signal plc.conveyor_running = 1")


def test_heartbeat_must_keep_changing() -> None:
    table = SignalTable()
    hb = HeartbeatPermissive("hb", table, "plc.heartbeat", timeout_s=1.0)
    assert not hb.read(0.0).holds
    for i in range(5):
        table.set("plc.heartbeat", i, now_s=i * 0.5)
        assert hb.read(i * 0.5).holds
    # the fieldbus keeps refreshing the value but the PLC's counter froze at 4 (at t = 2.0)
    table.set("plc.heartbeat", 4, now_s=3.2)
    r = hb.read(3.2)
    assert r == Reading(False, "heartbeat plc.heartbeat unchanged for 1.20 s (limit 1 s)")
    table.set("plc.heartbeat", 5, now_s=3.3)
    assert hb.read(3.3).holds


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("", True, "signal name '' must be a non-empty string"),
        ("plc.x", math.nan, "signal plc.x: value nan is not a finite number"),
        ("plc.x", "on", "signal plc.x: value 'on' is not a bool or a number"),
    ],
)
def test_signal_table_rejects_bad_values(name: str, value: object, message: str) -> None:
    with pytest.raises(SignalError) as info:
        SignalTable().set(name, value, 0.0)  # type: ignore[arg-type]
    assert str(info.value) == message


@pytest.mark.parametrize(
    ("safety_pin", "other"),
    [
        ("GPIO27", {"gpio": {}}),  # [gpio] estop_aux's default pin
        ("BOARD13", {"gpio": {}}),  # the same wire (BCM 27) by its header position
        (12, {"motion": {"driver": "gpio-stepper"}}),  # the stepper's STEP pin
    ],
)
def test_a_pin_claimed_twice_is_a_config_error_naming_both_keys(safety_pin: object, other: dict) -> None:
    with pytest.raises(
        ConfigError, match=r"is used by both .* and safety\.estop_healthy|safety\.estop_healthy and"
    ):
        config_from_dict({"safety": {"estop_healthy": {"source": "gpio", "pin": safety_pin}}, **other})


def test_build_supervisor_from_config_mixes_gpio_and_signals(factory: MockFactory) -> None:
    cfg = config_from_dict(
        {
            "safety": {
                "estop_healthy": {"source": "gpio", "pin": 23, "pull_up": False},
                "guard_closed": {"source": "gpio", "pin": 24},
            },
            "gpio": {"home": {"enabled": False}},  # GPIO23 is the e-stop input here
        }
    ).safety
    table = SignalTable()
    sup = build_supervisor(cfg, clock=VirtualClock(), signals=table, pin_factory=factory)
    snap = sup.snapshot()
    assert snap[Permissive.ESTOP_HEALTHY] == Reading(False, "input 23 is inactive")
    assert snap[Permissive.CONVEYOR_STOPPED].detail == "signal plc.conveyor_running has never been received"
    assert snap[Permissive.RIG_HOMED] == Reading(False, "no source configured")  # no rig attached yet
    factory.pin(23).drive_high()
    assert sup.snapshot()[Permissive.ESTOP_HEALTHY].holds
    sup.close()


@pytest.mark.parametrize(
    ("safety", "fragment"),
    [
        ({"guard_closed": {"source": "bypass"}}, "does not match any of the expected tags: 'gpio', 'signal'"),
        ({"guard_closed": {"source": "gpio"}}, "safety.guard_closed.gpio.pin"),
        ({"estop_healthy": {"source": "heartbeat", "signal": "x"}}, "expected tags: 'gpio', 'signal'"),
        ({"enabled": False}, "safety.enabled is not a known key"),
        ({"rig_homed": {"source": "signal", "signal": "x"}}, "safety.rig_homed is not a known key"),
        (
            {"conveyor_stopped": {"source": "signal", "signal": "c", "max_age_s": 0}},
            "safety.conveyor_stopped.signal.max_age_s = 0 : Input should be greater than 0",
        ),
        ({"poll_s": 2}, "safety.poll_s = 2 : Input should be less than or equal to 0.5"),
    ],
)
def test_bad_safety_config_is_refused_and_nothing_can_be_switched_off(
    safety: dict[str, object], fragment: str
) -> None:
    with pytest.raises(ConfigError) as info:
        config_from_dict({"safety": safety})
    assert fragment in str(info.value)


def test_signal_table_keeps_when_a_value_last_changed() -> None:
    table = SignalTable()
    table.set("plc.heartbeat", 7, now_s=1.0)
    table.set("plc.heartbeat", 7, now_s=2.0)
    sig = table.get("plc.heartbeat")
    assert sig is not None and (sig.updated_s, sig.changed_s) == (2.0, 1.0)
    table.set("plc.heartbeat", 8, now_s=3.0)
    sig = table.get("plc.heartbeat")
    assert sig is not None and (sig.updated_s, sig.changed_s) == (3.0, 3.0)
