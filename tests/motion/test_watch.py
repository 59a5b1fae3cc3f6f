"""The axis's judgments while it moves (edge.motion.watch), alone: no drive, no clock."""

from __future__ import annotations

from dataclasses import replace

from edge.faults import FaultCode
from edge.motion.config import RailSection
from edge.motion.driver import DriveStatus
from edge.motion.watch import MoveWatch, SettleWatch, drive_fault

TUNING = RailSection().tuning()


def test_a_move_that_keeps_progressing_is_fine_until_its_time_limit() -> None:
    w = MoveWatch(TUNING, "deg", "move", t0=0.0, timeout_s=2.0, start_position=0.0)
    step = 10 * TUNING.stall_min_progress
    t = 0.0
    for i in range(1, 20):
        t = i * 0.1
        assert w.check(t, i * step) is None
    verdict = w.check(2.5, 25 * step)
    assert verdict is not None and verdict[0] is FaultCode.AXIS_MOVE_TIMEOUT
    assert "move: not done after 2.50 s (limit 2.00 s)" in verdict[1]


def test_a_move_stuck_longer_than_the_stall_window_is_a_stall() -> None:
    w = MoveWatch(TUNING, "deg", "home search", t0=0.0, timeout_s=60.0, start_position=5.0)
    assert w.check(0.5 * TUNING.stall_window_s, 5.0) is None
    verdict = w.check(1.5 * TUNING.stall_window_s, 5.0)
    assert verdict is not None and verdict[0] is FaultCode.AXIS_STALL
    assert verdict[1].startswith("home search: position stuck at 5.000 deg")


def test_settling_needs_the_settle_time_inside_the_tolerance() -> None:
    tun = replace(TUNING, settle_s=0.2, timeout_margin_s=1.0)
    w = SettleWatch(tun, "deg", target=10.0, deadline=1.2)
    assert w.check(0.0, 10.0) is False
    assert w.check(0.1, 10.0 + 2 * tun.in_position_tol) is False  # left the band: the clock restarts
    assert w.check(0.2, 10.0) is False
    assert w.check(0.45, 10.0) is True


def test_a_drive_sitting_still_short_of_the_target_stalled_one_hunting_failed_to_settle() -> None:
    tun = replace(TUNING, settle_s=0.2, timeout_margin_s=0.5)
    still = SettleWatch(tun, "deg", target=10.0, deadline=0.7)
    for t in (0.0, 0.3, 0.6):
        assert still.check(t, 9.0) is False
    verdict = still.check(0.8, 9.0)
    assert verdict not in (True, False) and verdict[0] is FaultCode.AXIS_STALL  # type: ignore[index]
    hunting = SettleWatch(tun, "deg", target=10.0, deadline=0.7)
    for i, t in enumerate((0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)):
        assert hunting.check(t, 9.0 if i % 2 else 11.0) is False
    verdict = hunting.check(0.75, 11.0)
    assert verdict not in (True, False) and verdict[0] is FaultCode.AXIS_MOVE_TIMEOUT  # type: ignore[index]


def test_drive_readings_that_fault_the_axis() -> None:
    ok = DriveStatus(position=0.0, moving=False, homed=True, home_switch=False)
    assert drive_fault(ok, TUNING, homed=True, unit="deg") is None
    assert drive_fault(replace(ok, fault="overcurrent"), TUNING, True, "deg") == (
        FaultCode.AXIS_DRIVE_FAULT,
        "overcurrent",
    )
    limit = drive_fault(replace(ok, limit_switch=True), TUNING, True, "deg")
    assert limit is not None and limit[0] is FaultCode.AXIS_LIMIT_SWITCH
    lost = drive_fault(replace(ok, homed=False), TUNING, True, "deg")
    assert lost is not None and lost[0] is FaultCode.AXIS_LOST_HOME
    assert drive_fault(replace(ok, homed=False), TUNING, False, "deg") is None  # not homed yet: nothing lost
    # The home cam seen well past its edge, away from the homing end: the reference slipped.
    far = TUNING.home_switch_at - TUNING.home_direction * (TUNING.home_window + 1.0)
    slipped = drive_fault(replace(ok, position=far, home_switch=True), TUNING, True, "deg")
    assert slipped is not None and slipped[0] is FaultCode.AXIS_LOST_HOME and "past its edge" in slipped[1]
