"""Trapezoidal velocity profiles: pure arithmetic shared by the sim, the stepper and move timeouts.

Units are the axis's own (degrees for the rail, millimetres for the lift); times are seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TrapezoidProfile:
    """A rest-to-rest move from ``start`` to ``target`` with speed and acceleration limits.

    When the distance is too short to reach ``max_speed`` the profile is triangular.
    """

    start: float
    target: float
    max_speed: float
    accel: float

    def __post_init__(self) -> None:
        for name in ("start", "target", "max_speed", "accel"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"profile {name} = {v!r} is not a finite number")
        if self.max_speed <= 0 or self.accel <= 0:
            raise ValueError(f"profile speed {self.max_speed} and accel {self.accel} must both be > 0")

    @property
    def distance(self) -> float:
        return abs(self.target - self.start)

    @property
    def peak_speed(self) -> float:
        """The highest speed reached: ``max_speed`` or less for a triangular profile."""
        return min(self.max_speed, math.sqrt(self.distance * self.accel))

    @property
    def accel_time(self) -> float:
        return self.peak_speed / self.accel

    @property
    def cruise_time(self) -> float:
        v = self.peak_speed
        if v == 0:
            return 0.0
        return max(0.0, (self.distance - v * v / self.accel) / v)

    @property
    def duration(self) -> float:
        return 2 * self.accel_time + self.cruise_time

    def at(self, t: float) -> tuple[float, float]:
        """(position, signed velocity) ``t`` seconds after the start (clamped to the ends)."""
        sign = 1.0 if self.target >= self.start else -1.0
        v, ta, tc = self.peak_speed, self.accel_time, self.cruise_time
        # A move too short to take any time (a distance so small that distance × accel underflows)
        # is over at once: at its end, never stuck at its start.
        if self.distance == 0 or t >= self.duration:
            return self.target, 0.0
        if t <= 0:
            return self.start, 0.0
        if t < ta:
            s, vel = 0.5 * self.accel * t * t, self.accel * t
        elif t < ta + tc:
            s, vel = 0.5 * v * ta + v * (t - ta), v
        elif t < 2 * ta + tc:
            td = 2 * ta + tc - t
            s, vel = self.distance - 0.5 * self.accel * td * td, self.accel * td
        else:
            return self.target, 0.0
        return self.start + sign * s, sign * vel


class BrakeProfile:
    """Braking from (position, velocity) to rest at constant deceleration."""

    def __init__(self, position: float, velocity: float, decel: float) -> None:
        if not decel > 0:
            raise ValueError(f"brake deceleration {decel!r} must be > 0")
        self.position, self.velocity, self.decel = position, velocity, decel
        self.duration = abs(velocity) / decel

    def at(self, t: float) -> tuple[float, float]:
        """(position, signed velocity) ``t`` seconds after braking began (clamped to rest)."""
        t = min(max(t, 0.0), self.duration)
        sign = 1.0 if self.velocity >= 0 else -1.0
        v = self.velocity - sign * self.decel * t
        return self.position + self.velocity * t - sign * 0.5 * self.decel * t * t, v


def move_time_s(distance: float, max_speed: float, accel: float) -> float:
    """Time for a rest-to-rest move of ``distance`` (absolute) under the given limits."""
    return TrapezoidProfile(0.0, abs(distance), max_speed, accel).duration


def stopping_distance(speed: float, accel: float) -> float:
    """Distance needed to brake from ``speed`` to rest at ``accel``."""
    return speed * speed / (2 * accel)
