"""Pin factories by name, imported only when chosen."""

from __future__ import annotations

import pytest

from edge.errors import FieldbusError
from edge.gpio.base import GpioError
from edge.gpio.factory import PIN_FACTORIES, make_pin_factory


def test_pin_factory_by_name() -> None:
    assert type(make_pin_factory("mock")).__name__ == "MockFactory"
    with pytest.raises(FieldbusError, match="'nonsense' is not one of mock, lgpio, rpigpio"):
        make_pin_factory("nonsense")


def test_every_configurable_name_is_a_registered_factory() -> None:
    from typing import get_args

    from edge.gpio.config import GpioSection

    annotation = GpioSection.model_fields["pin_factory"].annotation
    assert get_args(annotation) == tuple(PIN_FACTORIES)


def test_a_factory_that_cannot_start_names_the_factory(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(PIN_FACTORIES, "broken", "edge.gpio.no_such_module:Factory")
    with pytest.raises(GpioError, match=r"gpio.pin_factory 'broken' needs a library that is not installed"):
        make_pin_factory("broken")
    assert issubclass(GpioError, FieldbusError)
