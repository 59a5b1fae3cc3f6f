"""Pin factories by name, imported only when chosen."""

from __future__ import annotations

from pathlib import Path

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


def _without_gpiozero_lgpio(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.delitem(sys.modules, "gpiozero.pins.lgpio", raising=False)


def test_lgpio_missing_says_how_to_install_it_and_what_to_use_off_a_pi(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import sys

    _without_gpiozero_lgpio(monkeypatch)
    monkeypatch.setitem(sys.modules, "lgpio", None)  # as on a fresh Pi's venv: import lgpio fails
    with pytest.raises(GpioError) as err:
        make_pin_factory("lgpio")
    text = str(err.value)
    assert text.startswith("gpio.pin_factory 'lgpio' needs a library that is not installed (")
    assert (
        "sudo deploy/install.sh" in text
        and "PYPI=1 /opt/edge/venv/bin/pip install 'lgpio>=0.2.2,<0.3'" in text
    )
    assert 'pin_factory = "mock"' in text


def test_the_empty_placeholder_lgpio_is_named_as_not_the_real_one(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys
    import types

    _without_gpiozero_lgpio(monkeypatch)
    monkeypatch.setitem(sys.modules, "lgpio", types.ModuleType("lgpio"))  # PyPI's lgpio 0.0.0.2: empty
    with pytest.raises(GpioError, match=r"'lgpio': the installed library is not the real one \(.*lgpio"):
        make_pin_factory("lgpio")


def test_lgpio_without_a_gpio_chip_says_what_the_pi_needs(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys
    import types

    class LgpioError(Exception):
        pass

    def no_chip(chip: int) -> int:
        raise LgpioError("can not open gpiochip")

    fake = types.ModuleType("lgpio")
    fake.error = LgpioError  # type: ignore[attr-defined]
    fake.gpiochip_open = no_chip  # type: ignore[attr-defined]
    fake.__dict__["__getattr__"] = lambda name: 0  # the constants gpiozero reads (SET_BIAS_DISABLE...)
    _without_gpiozero_lgpio(monkeypatch)
    monkeypatch.setitem(sys.modules, "lgpio", fake)
    with pytest.raises(GpioError, match=r"cannot start on this machine \(.*\): it needs /dev/gpiochip\* and"):
        make_pin_factory("lgpio")


def test_the_station_started_on_the_rig_config_without_lgpio_says_what_to_do(tmp_path: Path) -> None:
    import importlib.util
    import os
    import subprocess
    import sys

    if importlib.util.find_spec("lgpio") is not None:
        pytest.skip("lgpio is installed here: the station would get past the pin factory")
    root = Path(__file__).resolve().parents[2]
    res = subprocess.run(
        [sys.executable, "-m", "edge", "run", "-c", str(root / "deploy" / "edge.rig.example.toml"),
         "--state-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(root)},
    )  # fmt: skip
    assert res.returncode == 1
    assert "Traceback" not in res.stderr
    assert "error: gpio.pin_factory 'lgpio' needs a library that is not installed" in res.stderr
    assert "sudo deploy/install.sh" in res.stderr
