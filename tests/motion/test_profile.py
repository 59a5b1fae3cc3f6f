from __future__ import annotations

import math

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from edge.motion.profile import TrapezoidProfile, move_time_s, stopping_distance


def test_trapezoid_reaches_cruise_speed_on_a_long_move() -> None:
    p = TrapezoidProfile(0.0, 60.0, 30.0, 60.0)
    # 0.5 s accelerating (7.5 deg), 1.5 s cruising (45 deg), 0.5 s braking (7.5 deg)
    assert p.peak_speed == 30.0
    assert p.duration == pytest.approx(2.5)
    assert p.at(0.0) == (0.0, 0.0) and p.at(-1.0) == (0.0, 0.0)
    assert p.at(0.5) == pytest.approx((7.5, 30.0))
    assert p.at(1.25) == pytest.approx((30.0, 30.0))
    assert p.at(2.5) == (60.0, 0.0)
    assert p.at(99.0) == (60.0, 0.0)


def test_short_move_is_triangular_and_negative_moves_mirror() -> None:
    p = TrapezoidProfile(10.0, 6.0, 30.0, 60.0)
    assert p.peak_speed == pytest.approx(math.sqrt(4 * 60))
    assert p.cruise_time == 0.0
    pos, vel = p.at(p.duration / 2)
    assert pos == pytest.approx(8.0) and vel < 0
    assert move_time_s(-4.0, 30.0, 60.0) == pytest.approx(p.duration)


def test_zero_distance_and_stopping_distance() -> None:
    assert TrapezoidProfile(5.0, 5.0, 10.0, 10.0).duration == 0.0
    assert stopping_distance(30.0, 60.0) == pytest.approx(7.5)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((0.0, math.nan, 1.0, 1.0), "profile target = nan is not a finite number"),
        ((0.0, 1.0, 0.0, 1.0), "profile speed 0.0 and accel 1.0 must both be > 0"),
        ((0.0, 1.0, 1.0, -2.0), "profile speed 1.0 and accel -2.0 must both be > 0"),
    ],
)
def test_bad_profiles_are_refused(args: tuple[float, float, float, float], message: str) -> None:
    with pytest.raises(ValueError) as info:
        TrapezoidProfile(*args)
    assert str(info.value) == message


@settings(max_examples=200, deadline=None)
@given(
    start=st.floats(-180, 180),
    target=st.floats(-180, 180),
    speed=st.floats(0.1, 200),
    accel=st.floats(0.1, 2000),
    frac=st.floats(0, 1),
)
# Found by hypothesis: distance × accel underflows to 0, so the move takes no time; it must still end
# on its target rather than report its start.
@example(start=0.0, target=5e-324, speed=1.0, accel=0.5, frac=0.0)
def test_profile_stays_within_its_limits_and_ends_at_rest_on_target(
    start: float, target: float, speed: float, accel: float, frac: float
) -> None:
    p = TrapezoidProfile(start, target, speed, accel)
    pos, vel = p.at(frac * p.duration)
    lo, hi = min(start, target), max(start, target)
    assert lo - 1e-9 <= pos <= hi + 1e-9
    assert abs(vel) <= speed + 1e-9
    assert p.at(p.duration) == (target, 0.0) or p.distance == 0
    assert move_time_s(target - start, speed, accel) == pytest.approx(p.duration)
    # never slower than cruising the whole way, never faster than the speed limit allows
    assert p.duration >= p.distance / speed - 1e-9
