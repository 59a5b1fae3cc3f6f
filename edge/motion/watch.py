"""The judgments an axis makes while it moves, as pure functions of time, position and drive status.

`edge.motion.base.Axis` polls its drive and asks these whether the move has stalled, timed out,
failed to settle, or lost its reference; they hold no I/O and no clock, so they are tested alone
(`tests/motion/test_watch.py`).  A judgment is a `Verdict`: the fault code and its message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from edge.faults import FaultCode
from edge.motion.driver import AxisTuning, DriveStatus

Verdict = tuple[FaultCode, str]


@dataclass
class MoveWatch:
    """A move from ``t0``: stalled when the position has not moved by ``stall_min_progress`` for
    ``stall_window_s``, timed out after ``timeout_s``."""

    tuning: AxisTuning
    unit: str
    what: str
    t0: float
    timeout_s: float
    start_position: float
    _progress_t: float = field(init=False)
    _progress_pos: float = field(init=False)

    def __post_init__(self) -> None:
        self._progress_t, self._progress_pos = self.t0, self.start_position

    def check(self, now: float, position: float) -> Verdict | None:
        tun = self.tuning
        if abs(position - self._progress_pos) >= tun.stall_min_progress or math.isnan(self._progress_pos):
            self._progress_t, self._progress_pos = now, position
        elif now - self._progress_t > tun.stall_window_s:
            return (
                FaultCode.AXIS_STALL,
                f"{self.what}: position stuck at {position:.3f} {self.unit} for "
                f"{now - self._progress_t:.2f} s (less than {tun.stall_min_progress:g} {self.unit})",
            )
        if now - self.t0 > self.timeout_s:
            return (
                FaultCode.AXIS_MOVE_TIMEOUT,
                f"{self.what}: not done after {now - self.t0:.2f} s (limit {self.timeout_s:.2f} s), "
                f"at {position:.3f} {self.unit}",
            )
        return None


@dataclass
class SettleWatch:
    """Settling at ``target``: settled once the position has stayed within the tolerance for
    ``settle_s``; past the deadline (settle time plus margin) a drive that sits still outside the
    tolerance has stalled, and one that keeps moving around the target has failed to settle."""

    tuning: AxisTuning
    unit: str
    target: float
    deadline: float
    _within_since: float | None = None
    _recent: list[tuple[float, float]] = field(default_factory=list)

    def check(self, now: float, position: float) -> bool | Verdict:
        """True: settled; False: keep waiting; a verdict: the fault."""
        tun = self.tuning
        inside = abs(position - self.target) <= tun.in_position_tol
        if not inside:
            self._within_since = None
        elif self._within_since is None:
            self._within_since = now
        if self._within_since is not None and now - self._within_since >= tun.settle_s:
            return True
        self._recent = [(t, p) for t, p in self._recent if now - t <= tun.stall_window_s] + [(now, position)]
        if now <= self.deadline:
            return False
        spread = max(p for _, p in self._recent) - min(p for _, p in self._recent)
        if spread < tun.stall_min_progress:
            off = abs(position - self.target)
            return (
                FaultCode.AXIS_STALL,
                f"drive stopped at {position:.3f} {self.unit}, {off:.3f} {self.unit} short of "
                f"the target {self.target:g} {self.unit}",
            )
        return (
            FaultCode.AXIS_MOVE_TIMEOUT,
            f"did not settle within ±{tun.in_position_tol:g} {self.unit} of {self.target:g} {self.unit} "
            f"for {tun.settle_s:g} s (last {position:.3f} {self.unit})",
        )


def drive_fault(st: DriveStatus, tuning: AxisTuning, homed: bool, unit: str) -> Verdict | None:
    """What a drive reading says is wrong: its own fault, a limit switch, or a lost position
    reference (the drive says so, or the home cam is seen on the wrong side of its edge)."""
    if st.fault:
        return FaultCode.AXIS_DRIVE_FAULT, st.fault
    if st.limit_switch:
        return FaultCode.AXIS_LIMIT_SWITCH, f"limit switch active at {st.position:.3f} {unit}"
    if homed and not st.homed:
        return FaultCode.AXIS_LOST_HOME, "the drive reports its position reference lost"
    # The home cam is active from its edge towards the homing end; seeing it on the other side of
    # the edge means the position reference has slipped.
    away = (st.position - tuning.home_switch_at) * -tuning.home_direction
    if homed and st.home_switch and away > tuning.home_window:
        return (
            FaultCode.AXIS_LOST_HOME,
            f"home switch active at {st.position:.3f} {unit}, {away:.3f} {unit} past its edge "
            f"at {tuning.home_switch_at:g} {unit} (window {tuning.home_window:g})",
        )
    return None
