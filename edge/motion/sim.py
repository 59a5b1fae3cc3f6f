"""The simulated axis drive: a trapezoidal profile on an injected clock, with faults you can inject.

It models a closed-loop drive: the mechanism follows the commanded profile; the encoder reports the
mechanism's position plus noise, relative to wherever the counter was zeroed (at power-on the counter
reads 0 whatever the true position, which is why homing exists).  The home switch is a cam: active
from its edge to the end of travel on the homing side.  Hardware limit switches sit beyond the soft
limits.  After a move the mechanism rings around the target with a decaying overshoot, so the
axis's settle time has something to wait out.

Faults (`SimFault`), armed with `inject()` and consumed by the next move:

* ``STALL``: after travelling ``after`` units the mechanism jams; the profile keeps "running".
* ``TIMEOUT``: the mechanism only manages ``slow_factor`` of the commanded speed and acceleration.
* ``LOST_HOME``: after travelling ``after`` units the encoder reference slips by ``slip`` units and
  the drive reports itself unhomed.

Time comes from the injected clock only, so with a `VirtualClock` a move runs in virtual time.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

from edge.clock import Clock
from edge.errors import ConfigError
from edge.motion.driver import DriveStatus
from edge.motion.errors import DriveError
from edge.motion.profile import BrakeProfile, TrapezoidProfile

if TYPE_CHECKING:
    from edge.motion.base import Axis
    from edge.motion.config import MotionSection
    from edge.motion.driver import AxisDriver
    from edge.motion.registry import DriverParts


class SimFault(Enum):
    STALL = "stall"
    TIMEOUT = "timeout"
    LOST_HOME = "lost_home"


@dataclass(frozen=True)
class _Armed:
    fault: SimFault
    after: float
    slow_factor: float
    slip: float


class SimAxisDriver:
    """A simulated drive (see the module docstring); positions in the axis's units."""

    native_homing = False

    def __init__(
        self,
        name: str,
        *,
        clock: Clock,
        home_switch_at: float,
        home_direction: int,
        limit_min_at: float,
        limit_max_at: float,
        start_position: float = 0.0,
        position_noise: float = 0.0,
        overshoot: float = 0.0,
        ring_time_constant_s: float = 0.05,
        seed: int = 0,
    ) -> None:
        for label, v in (("position_noise", position_noise), ("overshoot", overshoot)):
            if not math.isfinite(v) or v < 0:
                raise ConfigError(f"sim {name}: {label} = {v!r} must be a finite number >= 0")
        if not limit_min_at < start_position < limit_max_at:
            raise ConfigError(
                f"sim {name}: start position {start_position} is not between the limit switches "
                f"{limit_min_at}..{limit_max_at}"
            )
        self.name = name
        self._clock = clock
        self._home_at = home_switch_at
        self._home_dir = home_direction
        self._limits = (limit_min_at, limit_max_at)
        self._noise = position_noise
        self._overshoot = overshoot
        self._tau = ring_time_constant_s
        self._rng = random.Random(seed)
        self._true = start_position  # mechanism position when no segment runs
        self._offset = -start_position  # counter = true + offset: the counter reads 0 at power-on
        self._segment: TrapezoidProfile | BrakeProfile | None = None
        self._seg_t0 = 0.0
        self._accel = 1.0
        self._ring_sign = 0.0
        self._homed = False
        self.energised = False
        self._armed: _Armed | None = None
        self._active: _Armed | None = None
        self._move_origin = start_position
        self._jam_at: float | None = None
        self.moves: list[tuple[float, float, float]] = []  # (target, speed, accel) as commanded

    # -- test and demo hooks --------------------------------------------------------------------

    def inject(
        self, fault: SimFault, *, after: float = 0.0, slow_factor: float = 0.2, slip: float = 5.0
    ) -> None:
        """Arm a fault for the next move (see the module docstring)."""
        if not math.isfinite(after) or after < 0:
            raise ValueError(f"sim {self.name}: inject after = {after!r} must be >= 0")
        if not 0 < slow_factor < 1:
            raise ValueError(f"sim {self.name}: slow_factor = {slow_factor!r} must be between 0 and 1")
        self._armed = _Armed(fault, after, slow_factor, slip)

    @property
    def true_position(self) -> float:
        """Where the mechanism really is (not what the encoder says)."""
        return self._mechanism(self._clock.now())[0]

    # -- AxisDriver -----------------------------------------------------------------------------

    async def enable(self) -> None:
        self.energised = True

    async def disable(self) -> None:
        # a de-energised motor stops driving: the mechanism brakes to rest on friction
        self._brake(self._clock.now())
        self.energised = False

    async def begin_move(self, target: float, speed: float, accel: float) -> None:
        if not self.energised:
            raise DriveError(f"sim {self.name}: move commanded while de-energised")
        now = self._clock.now()
        pos, vel = self._mechanism(now)
        if abs(vel) > 1e-9:
            raise DriveError(f"sim {self.name}: move commanded while moving at {vel:.3f}/s")
        self.moves.append((target, speed, accel))
        self._active, self._armed = self._armed, None
        self._jam_at = None
        if self._active is not None and self._active.fault is SimFault.TIMEOUT:
            speed, accel = speed * self._active.slow_factor, accel * self._active.slow_factor
        self._true = pos
        self._move_origin = pos
        self._accel = accel
        self._segment = TrapezoidProfile(pos, target - self._offset, speed, accel)
        self._seg_t0 = now
        self._ring_sign = 1.0 if target - self._offset >= pos else -1.0

    async def begin_home(self, speed: float) -> None:
        raise DriveError(
            f"sim {self.name}: the simulated drive has no native homing; the axis homes by switch"
        )

    async def halt(self) -> None:
        self._brake(self._clock.now())

    async def set_position(self, position: float) -> None:
        self._offset = position - self._mechanism(self._clock.now())[0]
        self._homed = True

    async def clear_fault(self) -> None:
        return None  # the simulated drive keeps no fault memory of its own; armed faults stay armed

    async def read_status(self) -> DriveStatus:
        now = self._clock.now()
        true_pos, _ = self._mechanism(now)
        moving = self._segment is not None and now - self._seg_t0 < self._segment.duration
        noise = self._rng.gauss(0.0, self._noise) if self._noise > 0 else 0.0
        lo, hi = self._limits
        return DriveStatus(
            position=true_pos + self._offset + noise,
            moving=moving,
            homed=self._homed,
            home_switch=(true_pos - self._home_at) * self._home_dir >= 0,
            limit_switch=true_pos <= lo or true_pos >= hi,
        )

    async def aclose(self) -> None:
        await self.disable()

    def __repr__(self) -> str:
        return f"SimAxisDriver({self.name!r}, true={self.true_position:.3f}, energised={self.energised})"

    # -- physics --------------------------------------------------------------------------------

    def _mechanism(self, now: float) -> tuple[float, float]:
        """True (position, velocity), including a jam, an encoder slip and the ringing after a move."""
        seg = self._segment
        if seg is None:
            return self._true, 0.0
        dt = now - self._seg_t0
        pos, vel = seg.at(dt)
        armed = self._active
        if armed is not None and abs(pos - self._move_origin) >= armed.after:
            if armed.fault is SimFault.STALL:
                if self._jam_at is None:
                    sign = 1.0 if pos >= self._move_origin else -1.0
                    self._jam_at = self._move_origin + sign * armed.after
                return self._jam_at, 0.0
            if armed.fault is SimFault.LOST_HOME:
                self._offset += armed.slip
                self._homed = False
                self._active = None
        after_end = dt - seg.duration
        if after_end >= 0 and isinstance(seg, TrapezoidProfile) and self._overshoot > 0:
            envelope = self._overshoot * math.exp(-after_end / self._tau)
            pos += self._ring_sign * envelope * math.cos(2 * math.pi * after_end / (4 * self._tau))
        return pos, vel

    def _brake(self, now: float) -> None:
        pos, vel = self._mechanism(now)
        if abs(vel) > 1e-9:
            self._segment = BrakeProfile(pos, vel, self._accel)
            self._seg_t0 = now
        else:
            self._true = pos if self._jam_at is not None or self._segment is None else self._resting(now)
            self._segment = None
        self._active = None

    def _resting(self, now: float) -> float:
        """Where the mechanism comes to rest when a finished move is halted (the ringing dies out)."""
        seg = self._segment
        assert seg is not None
        return seg.at(seg.duration)[0]


async def open_sim_drivers(cfg: MotionSection, parts: DriverParts) -> tuple[AxisDriver, AxisDriver | None]:
    """The ``sim`` entry of the axis-driver registry: simulated rail and (when enabled) lift."""
    s, clock = cfg.sim, parts.clock
    rail = SimAxisDriver(
        "rail",
        clock=clock,
        home_switch_at=cfg.rail.home_switch_deg,
        home_direction=cfg.rail.home_direction,
        limit_min_at=min(cfg.rail.soft_min_deg, cfg.rail.home_switch_deg) - s.limit_margin_deg,
        limit_max_at=cfg.rail.soft_max_deg + s.limit_margin_deg,
        start_position=s.start_deg,
        position_noise=s.position_noise_deg,
        overshoot=s.overshoot_deg,
        ring_time_constant_s=s.ring_time_constant_s,
        seed=s.seed,
    )
    if not cfg.lift.enabled:
        return rail, None
    lift = SimAxisDriver(
        "lift",
        clock=clock,
        home_switch_at=cfg.lift.home_switch_mm,
        home_direction=cfg.lift.home_direction,
        limit_min_at=min(cfg.lift.soft_min_mm, cfg.lift.home_switch_mm) - s.lift_limit_margin_mm,
        limit_max_at=cfg.lift.soft_max_mm + s.lift_limit_margin_mm,
        start_position=s.lift_start_mm,
        position_noise=s.lift_position_noise_mm,
        overshoot=s.lift_overshoot_mm,
        ring_time_constant_s=s.ring_time_constant_s,
        seed=s.seed + 1,
    )
    return rail, lift


def sim_drive(axis: Axis) -> SimAxisDriver:
    """The simulated drive behind ``axis``: the simulated plant's handle on the mechanism (where it
    truly is, `SimAxisDriver.true_position`, and the faults it can `SimAxisDriver.inject`).
    `ConfigError` naming the axis when it runs on a real drive (only ``driver = "sim"`` has one)."""
    driver = axis.driver
    if not isinstance(driver, SimAxisDriver):
        raise ConfigError(
            f'{axis.name}: the simulated plant needs the simulated drive (motion.driver = "sim"), '
            f"not {type(driver).__name__}"
        )
    return driver
