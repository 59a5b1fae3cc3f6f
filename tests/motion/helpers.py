"""Scripted fakes shared by the motion tests."""

from __future__ import annotations

from edge.clock import VirtualClock
from edge.faults import FaultCode
from edge.motion.base import MotionRefused
from edge.motion.config import RailSection, SimSection
from edge.motion.rig import RailAxis
from edge.motion.sim import SimAxisDriver
from edge.packml import MoveKind


class ScriptedGate:
    """A motion gate whose answers the test decides: refuse at start, or trip after n checks."""

    def __init__(self, *, refuse_start: bool = False, trip_after: int | None = None) -> None:
        self.refuse_start = refuse_start
        self.trip_after = trip_after
        self.starts: list[tuple[str, MoveKind]] = []
        self.checks = 0

    def require_start(self, axis: str, kind: MoveKind) -> None:
        self.starts.append((axis, kind))
        if self.refuse_start:
            raise MotionRefused("guard is open", FaultCode.GUARD_OPEN, "guard input low")

    def require_continue(self, axis: str, kind: MoveKind) -> None:
        self.checks += 1
        if self.trip_after is not None and self.checks > self.trip_after:
            raise MotionRefused("e-stop chain opened", FaultCode.ESTOP_CHAIN_OPEN, "e-stop input low")


def sim_rail(
    clock: VirtualClock,
    gate: ScriptedGate | None = None,
    rail: RailSection | None = None,
    sim: SimSection | None = None,
) -> tuple[RailAxis, SimAxisDriver]:
    rail = rail or RailSection()
    sim = sim or SimSection()
    driver = SimAxisDriver(
        "rail",
        clock=clock,
        home_switch_at=rail.home_switch_deg,
        home_direction=rail.home_direction,
        limit_min_at=rail.home_switch_deg - sim.limit_margin_deg,
        limit_max_at=rail.soft_max_deg + sim.limit_margin_deg,
        start_position=sim.start_deg,
        position_noise=sim.position_noise_deg,
        overshoot=sim.overshoot_deg,
        ring_time_constant_s=sim.ring_time_constant_s,
        seed=sim.seed,
    )
    axis = RailAxis("rail", driver, rail.tuning(), clock=clock, gate=gate or ScriptedGate())
    return axis, driver
