"""The axis-driver registry: one entry per driver, read by config validation and by `open_rig`."""

from __future__ import annotations

import asyncio
from dataclasses import replace
from typing import get_args

import pytest

from edge.clock import VirtualClock
from edge.errors import ConfigError
from edge.motion.base import AxisDriver
from edge.motion.config import AXIS_DRIVERS, MotionSection
from edge.motion.drivers import open_rig
from edge.motion.registry import DriverParts, driver_table
from edge.motion.sim import SimAxisDriver, open_sim_drivers
from tests.motion.helpers import ScriptedGate


def test_every_entry_names_a_sub_table_of_its_type_and_an_importable_opener() -> None:
    for spec in AXIS_DRIVERS.values():
        field = MotionSection.model_fields[spec.section]
        assert field.annotation is spec.section_type, spec.name
        assert callable(spec.load_opener()), spec.name
        for pin_field in spec.pin_fields:
            assert pin_field in spec.section_type.model_fields, (spec.name, pin_field)


def test_the_config_accepts_exactly_the_registered_names() -> None:
    assert get_args(MotionSection.model_fields["driver"].annotation) == tuple(AXIS_DRIVERS)


def test_the_chosen_drivers_sub_table_and_pins_come_from_its_entry() -> None:
    m = MotionSection.model_validate({"driver": "gpio-stepper", "gpio_stepper": {"step_pin": "BOARD32"}})
    assert m.driver_spec is AXIS_DRIVERS["gpio-stepper"]
    assert m.driver_section() is m.gpio_stepper
    assert m.claimed_pins()[0] == ("motion.gpio_stepper.step_pin", "BOARD32")
    assert MotionSection().claimed_pins() == []


def test_a_name_registered_twice_is_refused() -> None:
    spec = AXIS_DRIVERS["sim"]
    with pytest.raises(ValueError, match="axis driver 'sim' is registered twice"):
        driver_table(spec, spec)


_opened: list[str] = []


async def _open_twin(cfg: MotionSection, parts: DriverParts) -> tuple[AxisDriver, AxisDriver | None]:
    _opened.append(cfg.driver)
    return await open_sim_drivers(cfg, parts)


def test_open_rig_opens_the_entry_of_the_configured_name(monkeypatch: pytest.MonkeyPatch) -> None:
    twin = replace(AXIS_DRIVERS["sim"], opener="tests.motion.test_registry:_open_twin")
    monkeypatch.setitem(AXIS_DRIVERS, "sim", twin)
    _opened.clear()

    async def scenario() -> None:
        rig = await open_rig(MotionSection(), clock=VirtualClock(), gate=ScriptedGate())
        assert isinstance(rig.rail.driver, SimAxisDriver)
        await rig.aclose()

    asyncio.run(scenario())
    assert _opened == ["sim"]


def test_an_unregistered_name_from_a_direct_caller_is_a_config_error() -> None:
    cfg = MotionSection.model_construct(driver="servo")
    with pytest.raises(ConfigError, match=r"motion.driver = 'servo': not one of sim, gpio-stepper, plc-axis"):
        asyncio.run(open_rig(cfg, clock=VirtualClock(), gate=ScriptedGate()))
