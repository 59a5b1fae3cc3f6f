"""The `[gpio]` config section: the digital inputs wired straight to the Pi, and the pin back-end."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import Field, model_validator

from edge.config_base import Section, unit
from edge.gpio.factory import PIN_FACTORIES
from edge.typing import PinName

if TYPE_CHECKING:
    PinFactoryName = str
else:  # the names the factory registry knows, validated (and listed in the example config) by pydantic
    PinFactoryName = Literal[tuple(PIN_FACTORIES)]


class GpioInputSection(Section):
    enabled: bool = Field(True, description="false: not wired (e.g. the pin is a [safety] input instead)")
    pin: str = Field("", description="Pin name as gpiozero takes it (e.g. GPIO17, BOARD11)")
    pull: Literal["up", "down", "none"] = Field("up", description="Internal pull resistor")
    active_high: bool | None = Field(
        None, description="Only with pull none: whether a high level means active (a pull fixes it otherwise)"
    )
    debounce_s: float = Field(0.02, ge=0.0, le=1.0, json_schema_extra=unit("s"), description="Bounce time")

    @model_validator(mode="after")
    def _active_state(self) -> GpioInputSection:
        if self.enabled and not self.pin:
            raise ValueError("an enabled input needs a pin (or set enabled = false)")
        if self.pull == "none" and self.active_high is None:
            raise ValueError(f"pin {self.pin}: pull none needs active_high = true or false")
        if self.pull != "none" and self.active_high is not None:
            raise ValueError(
                f"pin {self.pin}: active_high is implied by pull {self.pull} "
                "(up: active low, down: active high)"
            )
        return self


class GpioSection(Section):
    """Digital inputs wired straight to the Pi (reported as events; the permissives read their own
    pins from ``[safety]``, and a pin can belong to one of them only)."""

    def wired(self) -> dict[str, GpioInputSection]:
        """The enabled inputs by name."""
        found = {"arrival": self.arrival, "estop_aux": self.estop_aux, "guard": self.guard, "home": self.home}
        return {k: v for k, v in found.items() if v is not None and v.enabled}

    def claimed_pins(self) -> list[tuple[str, PinName]]:
        """The pins the enabled inputs claim, as (config key, pin)."""
        return [(f"gpio.{n}", s.pin) for n, s in self.wired().items()]

    pin_factory: PinFactoryName = Field("lgpio", description="gpiozero pin back-end")
    arrival: GpioInputSection | None = Field(
        default_factory=lambda: GpioInputSection.model_validate({"pin": "GPIO17"}),
        description="Bag-arrival photo-eye",
    )
    estop_aux: GpioInputSection | None = Field(
        default_factory=lambda: GpioInputSection.model_validate({"pin": "GPIO27"}),
        description="E-stop relay auxiliary contact",
    )
    guard: GpioInputSection | None = Field(
        default_factory=lambda: GpioInputSection.model_validate({"pin": "GPIO22"}),
        description="Guard door switch",
    )
    home: GpioInputSection | None = Field(
        default_factory=lambda: GpioInputSection.model_validate({"pin": "GPIO23"}),
        description="Rail home switch",
    )

    @model_validator(mode="after")
    def _distinct_pins(self) -> GpioSection:
        pins = [
            s.pin
            for s in (self.arrival, self.estop_aux, self.guard, self.home)
            if s is not None and s.enabled
        ]
        dup = {p for p in pins if pins.count(p) > 1}
        if dup:
            raise ValueError(f"pin(s) used by more than one input: {', '.join(sorted(dup))}")
        return self
