"""A mock rail behind gpiozero MockFactory pins: it moves one microstep per STEP pulse."""

from __future__ import annotations

import itertools
from typing import Any

from gpiozero.pins.mock import MockFactory, MockPin

from edge.motion.config import GpioStepperSection, RailSection

CFG = GpioStepperSection(tick_s=0.005)  # 5.5556 full steps/deg × 16 = 88.89 steps/deg
RAIL = RailSection(homing_speed_deg_s=30.0, speed_deg_s=60.0, accel_deg_s2=240.0, settle_s=0.05)
SPD = CFG.steps_per_deg


class MockRail:
    """The mechanism behind the pins: moves one microstep per STEP pulse while ENABLE is asserted."""

    def __init__(self, factory: MockFactory, *, start_deg: float, limit_max_deg: float = 100.0) -> None:
        self.factory = factory
        self.true_steps = round(start_deg * SPD)
        self.home_edge_deg = RAIL.home_switch_deg
        self.limit_min_deg = -100.0
        self.limit_max_deg = limit_max_deg
        self.step_pin = factory.pin(CFG.step_pin, pin_class=StepPin, rail=self)
        self.dir_pin = factory.pin(CFG.dir_pin)
        self.enable_pin = factory.pin(CFG.enable_pin)
        self.home_pin = factory.pin(CFG.home_pin)
        self.limit_min_pin = factory.pin(CFG.limit_min_pin)
        self.limit_max_pin = factory.pin(CFG.limit_max_pin)

    @property
    def true_deg(self) -> float:
        return self.true_steps / SPD

    @property
    def energised(self) -> bool:
        return self.enable_pin.state == CFG.enable_active_high

    def rising_edges(self) -> int:
        s = self.step_pin.states
        return sum(1 for a, b in itertools.pairwise(s) if not a.state and b.state)

    def on_step(self) -> None:
        if self.energised:
            self.true_steps += 1 if self.dir_pin.state == CFG.dir_positive_high else -1
        self.update_switches()

    def update_switches(self) -> None:
        # switches close to ground (pulled up): closed = low
        for pin, closed in (
            (self.home_pin, self.true_deg <= self.home_edge_deg),
            (self.limit_min_pin, self.true_deg <= self.limit_min_deg),
            (self.limit_max_pin, self.true_deg >= self.limit_max_deg),
        ):
            if pin.function == "input":
                pin.drive_low() if closed else pin.drive_high()


class StepPin(MockPin):
    """A STEP input of the driver stage: each rising edge moves the mock rail."""

    def __init__(self, factory: Any, info: Any, rail: MockRail | None = None) -> None:
        super().__init__(factory, info)
        self.rail = rail

    def _change_state(self, value: bool) -> bool:
        changed: bool = super()._change_state(value)
        if changed and value and self.rail is not None:
            self.rail.on_step()
        return changed
