"""The `[motion]` config section: which drive moves the rig, and how each axis may move.

``[motion] driver`` picks the back-end by name (``sim``, ``gpio-stepper``, ``plc-axis``); each has
its own sub-table.  ``[motion.rail]`` (degrees) and ``[motion.lift]`` (millimetres, off unless
``enabled``) hold the motion rules the `Axis` enforces whatever the driver.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, Self

from pydantic import Field, model_validator

from edge.config_base import Section, unit
from edge.motion.base import AxisTuning
from edge.motion.registry import AxisDriverSpec, driver_table
from edge.typing import PinName


def check_homing(
    u: str,
    soft_min: float,
    soft_max: float,
    switch: float,
    direction: int,
    search: float,
    stall_s: float,
    poll_s: float,
) -> None:
    """An axis's homing and stall keys agree: the search reaches the switch from the far soft limit, and
    the stall window spans more than one poll.  Raises ValueError naming the keys."""
    far = soft_max if direction < 0 else soft_min
    if search < abs(switch - far):
        raise ValueError(
            f"homing_search_{u} {search:g} {u} does not reach home_switch_{u} {switch:g} {u} from the far "
            f"soft limit {far:g} {u} ({abs(switch - far):g} {u} away)"
        )
    if not stall_s > poll_s:
        raise ValueError(
            f"stall_window_s {stall_s:g} s must exceed poll_s {poll_s:g} s (a stall is seen between polls)"
        )


class RailSection(Section):
    """The rail angle axis (0 deg = camera straight above the belt)."""

    speed_deg_s: float = Field(default=30.0, gt=0, le=180, json_schema_extra=unit("deg/s"))
    accel_deg_s2: float = Field(default=60.0, gt=0, le=1000, json_schema_extra=unit("deg/s²"))
    soft_min_deg: float = Field(default=-90.0, ge=-180, le=180, json_schema_extra=unit("deg"))
    soft_max_deg: float = Field(default=90.0, ge=-180, le=180, json_schema_extra=unit("deg"))
    in_position_tol_deg: float = Field(default=0.2, gt=0, le=5, json_schema_extra=unit("deg"))
    settle_s: float = Field(
        default=0.3, ge=0, le=10, json_schema_extra=unit("s"), description="Still time before capture"
    )
    timeout_factor: float = Field(
        default=1.5, ge=1, le=10, description="Move time limit = profile time × factor + margin"
    )
    timeout_margin_s: float = Field(default=1.0, ge=0, le=60, json_schema_extra=unit("s"))
    stall_window_s: float = Field(default=0.5, gt=0, le=10, json_schema_extra=unit("s"))
    stall_min_progress_deg: float = Field(default=0.05, gt=0, le=10, json_schema_extra=unit("deg"))
    poll_s: float = Field(
        default=0.01, ge=0.001, le=1, json_schema_extra=unit("s"), description="Supervision period"
    )
    home_switch_deg: float = Field(default=-92.0, ge=-180, le=180, json_schema_extra=unit("deg"))
    home_direction: Literal[-1, 1] = Field(default=-1, description="Travel direction to find the home switch")
    homing_speed_deg_s: float = Field(default=10.0, gt=0, le=90, json_schema_extra=unit("deg/s"))
    homing_search_deg: float = Field(default=200.0, gt=0, le=400, json_schema_extra=unit("deg"))
    home_backoff_deg: float = Field(default=2.0, gt=0, le=30, json_schema_extra=unit("deg"))
    home_window_deg: float = Field(default=1.0, gt=0, le=30, json_schema_extra=unit("deg"))
    park_deg: float = Field(
        default=0.0, ge=-180, le=180, json_schema_extra=unit("deg"), description="Where homing ends"
    )

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        # soft_min_deg < soft_max_deg: every min/max pair is checked by `Section`
        if not self.soft_min_deg <= self.park_deg <= self.soft_max_deg:
            raise ValueError(
                f"park_deg {self.park_deg} is outside the soft limits "
                f"{self.soft_min_deg}..{self.soft_max_deg}"
            )
        check_homing(
            "deg", self.soft_min_deg, self.soft_max_deg, self.home_switch_deg, self.home_direction,
            self.homing_search_deg, self.stall_window_s, self.poll_s,
        )  # fmt: skip
        return self

    def tuning(self) -> AxisTuning:
        return AxisTuning(
            speed=self.speed_deg_s,
            accel=self.accel_deg_s2,
            soft_min=self.soft_min_deg,
            soft_max=self.soft_max_deg,
            in_position_tol=self.in_position_tol_deg,
            settle_s=self.settle_s,
            timeout_factor=self.timeout_factor,
            timeout_margin_s=self.timeout_margin_s,
            stall_window_s=self.stall_window_s,
            stall_min_progress=self.stall_min_progress_deg,
            poll_s=self.poll_s,
            home_switch_at=self.home_switch_deg,
            home_direction=self.home_direction,
            homing_speed=self.homing_speed_deg_s,
            homing_search=self.homing_search_deg,
            home_backoff=self.home_backoff_deg,
            home_window=self.home_window_deg,
            park_at=self.park_deg,
        )


class LiftSection(Section):
    """The optional camera lift (height above its lowest position)."""

    enabled: bool = False
    speed_mm_s: float = Field(default=50.0, gt=0, le=1000, json_schema_extra=unit("mm/s"))
    accel_mm_s2: float = Field(default=200.0, gt=0, le=10000, json_schema_extra=unit("mm/s²"))
    soft_min_mm: float = Field(default=0.0, ge=-100, le=2000, json_schema_extra=unit("mm"))
    soft_max_mm: float = Field(default=300.0, ge=-100, le=2000, json_schema_extra=unit("mm"))
    in_position_tol_mm: float = Field(default=0.5, gt=0, le=20, json_schema_extra=unit("mm"))
    settle_s: float = Field(default=0.3, ge=0, le=10, json_schema_extra=unit("s"))
    timeout_factor: float = Field(default=1.5, ge=1, le=10)
    timeout_margin_s: float = Field(default=1.0, ge=0, le=60, json_schema_extra=unit("s"))
    stall_window_s: float = Field(default=0.5, gt=0, le=10, json_schema_extra=unit("s"))
    stall_min_progress_mm: float = Field(default=0.2, gt=0, le=50, json_schema_extra=unit("mm"))
    poll_s: float = Field(default=0.01, ge=0.001, le=1, json_schema_extra=unit("s"))
    home_switch_mm: float = Field(default=-3.0, ge=-100, le=2000, json_schema_extra=unit("mm"))
    home_direction: Literal[-1, 1] = -1
    homing_speed_mm_s: float = Field(default=10.0, gt=0, le=500, json_schema_extra=unit("mm/s"))
    homing_search_mm: float = Field(default=400.0, gt=0, le=3000, json_schema_extra=unit("mm"))
    home_backoff_mm: float = Field(default=3.0, gt=0, le=100, json_schema_extra=unit("mm"))
    home_window_mm: float = Field(default=2.0, gt=0, le=100, json_schema_extra=unit("mm"))
    park_mm: float = Field(default=0.0, ge=-100, le=2000, json_schema_extra=unit("mm"))

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        # soft_min_mm < soft_max_mm: every min/max pair is checked by `Section`
        if not self.soft_min_mm <= self.park_mm <= self.soft_max_mm:
            raise ValueError(
                f"park_mm {self.park_mm} is outside the soft limits {self.soft_min_mm}..{self.soft_max_mm}"
            )
        check_homing(
            "mm", self.soft_min_mm, self.soft_max_mm, self.home_switch_mm, self.home_direction,
            self.homing_search_mm, self.stall_window_s, self.poll_s,
        )  # fmt: skip
        return self

    def tuning(self) -> AxisTuning:
        return AxisTuning(
            speed=self.speed_mm_s,
            accel=self.accel_mm_s2,
            soft_min=self.soft_min_mm,
            soft_max=self.soft_max_mm,
            in_position_tol=self.in_position_tol_mm,
            settle_s=self.settle_s,
            timeout_factor=self.timeout_factor,
            timeout_margin_s=self.timeout_margin_s,
            stall_window_s=self.stall_window_s,
            stall_min_progress=self.stall_min_progress_mm,
            poll_s=self.poll_s,
            home_switch_at=self.home_switch_mm,
            home_direction=self.home_direction,
            homing_speed=self.homing_speed_mm_s,
            homing_search=self.homing_search_mm,
            home_backoff=self.home_backoff_mm,
            home_window=self.home_window_mm,
            park_at=self.park_mm,
        )


class SimSection(Section):
    """The simulated drive (`edge.motion.sim`)."""

    time_scale: float = Field(
        default=1.0, ge=0, le=100, description="0 = as fast as possible (virtual time), 1 = real time"
    )
    start_deg: float = Field(
        default=35.0, ge=-180, le=180, json_schema_extra=unit("deg"), description="Rail angle at power-on"
    )
    position_noise_deg: float = Field(default=0.005, ge=0, le=1, json_schema_extra=unit("deg"))
    overshoot_deg: float = Field(
        default=0.3, ge=0, le=5, json_schema_extra=unit("deg"), description="Ringing after a move"
    )
    limit_margin_deg: float = Field(
        default=8.0,
        gt=0,
        le=45,
        json_schema_extra=unit("deg"),
        description="Hardware limits beyond the soft limits",
    )
    lift_start_mm: float = Field(default=120.0, ge=0, le=2000, json_schema_extra=unit("mm"))
    lift_position_noise_mm: float = Field(default=0.02, ge=0, le=5, json_schema_extra=unit("mm"))
    lift_overshoot_mm: float = Field(default=0.5, ge=0, le=20, json_schema_extra=unit("mm"))
    lift_limit_margin_mm: float = Field(default=10.0, gt=0, le=200, json_schema_extra=unit("mm"))
    ring_time_constant_s: float = Field(default=0.05, gt=0, le=2, json_schema_extra=unit("s"))
    seed: int = Field(default=0, ge=0)


class GpioStepperSection(Section):
    """A step/direction stepper driver on Raspberry Pi GPIO (rail only)."""

    # BCM numbers, clear of the [gpio] inputs' defaults (17, 22, 23, 27).
    step_pin: PinName = 12
    dir_pin: PinName = 16
    enable_pin: PinName = 20
    home_pin: PinName = 5
    limit_min_pin: PinName = 6
    limit_max_pin: PinName = 13
    enable_active_high: bool = Field(
        default=False, description="A4988/DRV8825/TMC ENABLE inputs are active low"
    )
    dir_positive_high: bool = Field(default=True, description="DIR level that moves towards positive angles")
    switches_pull_up: bool = Field(
        default=True, description="Switches close to ground (active low, pulled up)"
    )
    full_steps_per_deg: float = Field(
        default=5.5556,
        gt=0,
        le=1000,
        json_schema_extra=unit("steps/deg"),
        description="200 steps/rev × 10:1 gear / 360°",
    )
    microsteps: Literal[1, 2, 4, 8, 16, 32, 64, 128, 256] = 16
    max_step_rate_hz: float = Field(default=20000.0, gt=0, le=200000, json_schema_extra=unit("Hz"))
    tick_s: float = Field(
        default=0.002, ge=0.0005, le=0.05, json_schema_extra=unit("s"), description="Pulse burst period"
    )

    @property
    def steps_per_deg(self) -> float:
        return self.full_steps_per_deg * self.microsteps


class PlcAxisSection(Section):
    """The PLC moves the rig; the edge writes targets and requests over Modbus TCP."""

    host: str = Field(default="127.0.0.1", min_length=1)
    port: int = Field(default=502, ge=1, le=65535)
    device_id: int = Field(default=1, ge=0, le=255)
    timeout_s: float = Field(default=1.0, gt=0, le=30, json_schema_extra=unit("s"))
    rail_base_register: int = Field(
        default=100, ge=0, le=65530, description="First holding register of the rail block"
    )
    lift_base_register: int = Field(
        default=120, ge=0, le=65530, description="First holding register of the lift block"
    )
    rail_counts_per_deg: int = Field(
        default=100, ge=1, le=1000, description="Register counts per degree (100 = 0.01°)"
    )
    lift_counts_per_mm: int = Field(default=10, ge=1, le=1000, description="Register counts per millimetre")


AXIS_DRIVERS = driver_table(
    AxisDriverSpec(
        "sim", SimSection, "sim", "edge.motion.sim:open_sim_drivers", drives_lift=True, simulated=True
    ),
    AxisDriverSpec(
        "gpio-stepper",
        GpioStepperSection,
        "gpio_stepper",
        "edge.motion.gpio_stepper:open_gpio_stepper",
        drives_lift=False,
        pin_fields=("step_pin", "dir_pin", "enable_pin", "home_pin", "limit_min_pin", "limit_max_pin"),
    ),
    AxisDriverSpec(
        "plc-axis", PlcAxisSection, "plc_axis", "edge.motion.plc_axis:open_plc_axis", drives_lift=True
    ),
)
"""Every axis driver ``[motion] driver`` may name (see `edge.motion.registry`)."""

if TYPE_CHECKING:
    DriverName = str
else:  # the registry's names, validated (and listed in the example config) by pydantic
    DriverName = Literal[tuple(AXIS_DRIVERS)]


def _quoted(names: list[str]) -> str:
    quoted = [f'"{n}"' for n in names]
    return quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"


class MotionSection(Section):
    """The `[motion]` section."""

    driver: DriverName = Field(default="sim", description=f"The back-end: {_quoted(list(AXIS_DRIVERS))}")
    rail: RailSection = Field(default_factory=lambda: RailSection())
    lift: LiftSection = Field(default_factory=lambda: LiftSection())
    sim: SimSection = Field(default_factory=lambda: SimSection())
    gpio_stepper: GpioStepperSection = Field(default_factory=lambda: GpioStepperSection())
    plc_axis: PlcAxisSection = Field(default_factory=lambda: PlcAxisSection())

    @property
    def driver_spec(self) -> AxisDriverSpec:
        """The registry entry of the chosen driver."""
        return AXIS_DRIVERS[self.driver]

    def driver_section(self) -> Section:
        """The chosen driver's own sub-table (``[motion.sim]``, ``[motion.gpio_stepper]``, ...)."""
        section: Section = getattr(self, self.driver_spec.section)
        return section

    @model_validator(mode="after")
    def _driver_supports_axes(self) -> Self:
        spec = self.driver_spec
        if self.lift.enabled and not spec.drives_lift:
            lifts = " or ".join(s.name for s in AXIS_DRIVERS.values() if s.drives_lift and not s.simulated)
            raise ValueError(
                f"the {spec.name} driver drives the rail only; disable [motion.lift] or use {lifts}"
            )
        return self

    def claimed_pins(self) -> list[tuple[str, PinName]]:
        """The Pi pins the chosen driver drives or reads, as (config key, pin)."""
        spec, section = self.driver_spec, self.driver_section()
        return [(f"motion.{spec.section}.{name}", getattr(section, name)) for name in spec.pin_fields]
