"""The [gpio] section: each input's active state is unambiguous and no two inputs share a pin."""

from __future__ import annotations

import pytest

from edge.gpio.config import GpioInputSection, GpioSection


def test_config_rejects_ambiguous_active_state_and_shared_pins() -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="pull none needs active_high"):
        GpioInputSection.model_validate({"pin": "GPIO5", "pull": "none"})
    with pytest.raises(ValidationError, match="active_high is implied by pull up"):
        GpioInputSection.model_validate({"pin": "GPIO5", "pull": "up", "active_high": True})
    with pytest.raises(ValidationError, match="pin\\(s\\) used by more than one input: GPIO5"):
        GpioSection.model_validate({"arrival": {"pin": "GPIO5"}, "guard": {"pin": "GPIO5"}})
