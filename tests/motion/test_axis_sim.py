"""The shared axis logic on the simulated drive, in virtual time."""

from __future__ import annotations

import asyncio
import math
import re
import time
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from structlog.testing import capture_logs

from edge.clock import VirtualClock
from edge.errors import ConfigError
from edge.faults import FaultCode
from edge.motion.base import (
    AxisFault,
    AxisState,
    DriveError,
    MotionRefused,
    MotionStopped,
    MoveRejected,
)
from edge.motion.config import RailSection, SimSection
from edge.motion.sim import SimAxisDriver, SimFault
from edge.packml import MoveKind
from tests.motion.helpers import ScriptedGate, sim_rail


def run(scenario: Callable[[VirtualClock], Awaitable[Any]]) -> Any:
    clock = VirtualClock()
    return asyncio.run(scenario(clock))


def test_home_then_move_to_each_capture_angle_in_virtual_time() -> None:
    async def scenario(clock: VirtualClock) -> list[tuple[float, float]]:
        axis, sim = sim_rail(clock)
        assert axis.state is AxisState.IDLE and not axis.homed
        await axis.home()
        assert axis.homed and axis.ready_for_capture
        assert sim.true_position == pytest.approx(0.0, abs=0.05)  # parked at 0 in true coordinates
        out = []
        for target in (-60.0, 0.0, 60.0):
            t0 = clock.now()
            pos = await axis.move_to(target)
            out.append((pos, clock.now() - t0))
            assert axis.state is AxisState.IN_POSITION and axis.ready_for_capture
        return out

    wall0 = time.perf_counter()
    results = run(scenario)
    wall_s = time.perf_counter() - wall0
    for (pos, _), target in zip(results, (-60.0, 0.0, 60.0), strict=True):
        assert pos == pytest.approx(target, abs=0.2)
    # -60 from 0: 2.5 s trapezoid + >= 0.3 s settle; 0 -> 60 the same; 60 is 2.5 + settle
    for _, virtual_s in results:
        assert 2.8 <= virtual_s < 3.3
    assert wall_s < 2.0  # virtual time: about 25 s of motion in total runs far faster


def test_settle_waits_out_the_ringing_before_a_capture_may_start() -> None:
    async def scenario(clock: VirtualClock) -> tuple[float, float]:
        rail = RailSection(settle_s=0.3, in_position_tol_deg=0.05)
        axis, sim = sim_rail(clock, rail=rail, sim=SimSection(overshoot_deg=1.0, position_noise_deg=0.0))
        await axis.home()
        task = asyncio.create_task(axis.move_to(30.0))
        t0 = clock.now()
        profile_s = 1.0 + 0.5  # 30 deg at 30 deg/s, 60 deg/s²: 0.5 s ramps + 0.5 s cruise... = 1.5 s
        while clock.now() - t0 < profile_s + 0.01:
            await clock.sleep(0.01)
        assert not axis.ready_for_capture  # the profile is over but the rig is still ringing
        await task
        return clock.now() - t0, sim.true_position

    elapsed, true_pos = run(scenario)
    # ringing of 1 deg decays below 0.05 deg after tau*ln(20) = 0.15 s, then 0.3 s still
    assert 1.5 + 0.3 < elapsed < 1.5 + 0.6
    assert true_pos == pytest.approx(30.0, abs=0.05)


def test_move_before_homing_is_rejected_without_motion() -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, sim = sim_rail(clock)
        with pytest.raises(MoveRejected) as info:
            await axis.move_to(10.0)
        assert str(info.value) == "rail axis is not homed; home it before moving to 10 deg"
        assert sim.moves == [] and not sim.energised

    run(scenario)


@pytest.mark.parametrize(
    ("target", "message"),
    [
        (math.nan, "rail target nan deg is not a finite number"),
        (math.inf, "rail target inf deg is not a finite number"),
        (90.5, "rail target 90.5 deg is outside the soft limits -90..90 deg"),
        (-120, "rail target -120 deg is outside the soft limits -90..90 deg"),
        ("60", "rail target '60' is not a number"),
        (True, "rail target True is not a number"),
        (None, "rail target None is not a number"),
    ],
)
def test_bad_targets_are_rejected_with_a_clear_message(target: Any, message: str) -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, sim = sim_rail(clock)
        await axis.home()
        moves = len(sim.moves)
        with pytest.raises(MoveRejected) as info:
            await axis.move_to(target)
        assert str(info.value) == message
        assert isinstance(info.value, ValueError)
        assert len(sim.moves) == moves

    run(scenario)


def test_home_kind_is_not_a_move() -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, _ = sim_rail(clock)
        await axis.home()
        with pytest.raises(MoveRejected, match=r"use home\(\) for the homing sequence"):
            await axis.move_to(0.0, kind=MoveKind.HOME)

    run(scenario)


def test_stall_latches_a_fault_de_energises_and_refuses_until_reset() -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, sim = sim_rail(clock)
        await axis.home()
        sim.inject(SimFault.STALL, after=20.0)
        with capture_logs() as logs, pytest.raises(AxisFault) as info:
            await axis.move_to(60.0)
        assert info.value.code is FaultCode.AXIS_STALL
        assert re.match(
            r"rail axis fault 201 \(AXIS_STALL\): move to 60 deg: position stuck at (19\.99\d|20\.00\d) deg",
            str(info.value),
        )
        assert axis.state is AxisState.FAULT and axis.fault is info.value
        assert not sim.energised
        assert any(e["event"] == "axis_fault" and e["code"] == "AXIS_STALL" for e in logs)
        assert any(e["event"] == "de_energised" for e in logs)
        # latched: no motion until reset, and the reset itself never moves
        with pytest.raises(MoveRejected, match=r"latched fault \(AXIS_STALL\); reset it first"):
            await axis.move_to(0.0)
        moves = len(sim.moves)
        await axis.clear_fault()
        assert axis.state is AxisState.IDLE and axis.fault is None
        assert len(sim.moves) == moves and not sim.energised
        await axis.move_to(0.0)
        assert axis.ready_for_capture

    run(scenario)


def test_stall_on_a_short_move_is_caught_when_the_drive_finishes_short() -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, sim = sim_rail(clock, rail=RailSection(stall_window_s=5.0))
        await axis.home()
        sim.inject(SimFault.STALL, after=1.0)
        with pytest.raises(AxisFault) as info:
            await axis.move_to(3.0)
        assert info.value.code is FaultCode.AXIS_STALL
        assert "short of the target 3 deg" in info.value.cause

    run(scenario)


def test_slow_drive_times_out_from_distance_speed_and_margin() -> None:
    async def scenario(clock: VirtualClock) -> float:
        axis, sim = sim_rail(clock)
        await axis.home()
        sim.inject(SimFault.TIMEOUT, slow_factor=0.3)
        t0 = clock.now()
        with pytest.raises(AxisFault) as info:
            await axis.move_to(60.0)
        assert info.value.code is FaultCode.AXIS_MOVE_TIMEOUT
        assert "(limit 4.75 s)" in info.value.cause  # 2.5 s profile × 1.5 + 1 s margin
        assert not sim.energised
        return clock.now() - t0

    assert 4.75 <= run(scenario) < 4.9


def test_lost_home_reference_latches_and_unhomes() -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, sim = sim_rail(clock)
        await axis.home()
        sim.inject(SimFault.LOST_HOME, after=10.0)
        with pytest.raises(AxisFault) as info:
            await axis.move_to(-45.0)
        assert info.value.code is FaultCode.AXIS_LOST_HOME
        assert not axis.homed and not sim.energised
        await axis.clear_fault()
        with pytest.raises(MoveRejected, match="not homed"):
            await axis.move_to(0.0)
        await axis.home()
        await axis.move_to(-45.0)
        assert sim.true_position == pytest.approx(-45.0, abs=0.2)

    run(scenario)


def test_homing_fails_when_the_switch_is_out_of_reach() -> None:
    async def scenario(clock: VirtualClock) -> None:
        # `edge config check` refuses a search this short for this switch; the axis must still fault
        # when the switch is not found where the config says (moved, broken), so the check is skipped
        short = RailSection.model_construct(**{**RailSection().model_dump(), "homing_search_deg": 20.0})
        axis, sim = sim_rail(clock, rail=short)
        with pytest.raises(AxisFault) as info:
            await axis.home()
        assert info.value.code is FaultCode.AXIS_HOMING_FAILED
        assert re.fullmatch(
            r"home search: home switch did not close within 20 deg of -?0\.0\d\d deg", info.value.cause
        )
        assert not axis.homed and not sim.energised

    run(scenario)


@pytest.mark.parametrize("start_deg", [-90.0, -96.0])
def test_homing_from_on_the_switch_leaves_it_first(start_deg: float) -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        # at power-on the mechanism is already on the cam (active from -89 down to the end of travel)
        rail = RailSection(home_switch_deg=-89.0, soft_min_deg=-88.0)
        axis, sim = sim_rail(clock, rail=rail, sim=SimSection(start_deg=start_deg))
        await axis.home()
        assert axis.homed
        assert sim.moves[0][0] > 0  # the first move goes away from the switch (the counter read 0)
        assert sim.true_position == pytest.approx(0.0, abs=0.05)

    asyncio.run(scenario())


def test_fast_homing_whose_braking_overshoots_the_backoff_still_finds_the_edge() -> None:
    async def scenario(clock: VirtualClock) -> None:
        # braking from 30 deg/s at 60 deg/s² takes 7.5 deg, far more than the 2 deg backoff
        axis, sim = sim_rail(clock, rail=RailSection(homing_speed_deg_s=30.0))
        await axis.home()
        assert sim.true_position == pytest.approx(0.0, abs=0.05)
        await axis.move_to(-88.0)  # close to the switch edge at -92: no false lost-home
        assert sim.true_position == pytest.approx(-88.0, abs=0.2)

    run(scenario)


def test_stop_from_another_task_ends_the_move_where_it_is() -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, sim = sim_rail(clock)
        await axis.home()
        task = asyncio.create_task(axis.move_to(60.0))
        await clock.sleep(1.0)
        await axis.stop()
        with pytest.raises(MotionStopped, match=r"rail axis stopped at .* deg \(stop requested\)"):
            await task
        await clock.sleep(1.0)
        assert axis.state is AxisState.IDLE
        assert 10.0 < sim.true_position < 40.0  # braked part way
        assert sim.energised  # a plain stop holds position; only faults and trips de-energise
        await axis.move_to(60.0)  # and the axis is usable again
        assert axis.ready_for_capture

    run(scenario)


def test_gate_refusal_at_start_commands_no_motion() -> None:
    async def scenario(clock: VirtualClock) -> None:
        gate = ScriptedGate()
        axis, sim = sim_rail(clock, gate=gate)
        await axis.home()
        moves = len(sim.moves)
        gate.refuse_start = True
        with pytest.raises(MotionRefused, match="guard is open"):
            await axis.move_to(30.0)
        assert len(sim.moves) == moves and axis.state is AxisState.IN_POSITION
        assert gate.starts[-1] == ("rail", MoveKind.CAPTURE)

    run(scenario)


def test_interlock_drop_during_motion_stops_and_de_energises_at_once() -> None:
    async def scenario(clock: VirtualClock) -> None:
        gate = ScriptedGate()
        axis, sim = sim_rail(clock, gate=gate)
        await axis.home()
        gate.trip_after = gate.checks + 50  # 50 polls = 0.5 s into the move
        with pytest.raises(MotionStopped, match="stopped by interlock: e-stop chain opened"):
            await axis.move_to(60.0)
        assert not sim.energised and axis.state is AxisState.IDLE

    run(scenario)


def test_cancelled_move_halts_the_drive() -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, sim = sim_rail(clock)
        await axis.home()
        task = asyncio.create_task(axis.move_to(60.0))
        await clock.sleep(0.5)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        p = sim.true_position
        await clock.sleep(2.0)
        assert sim.true_position < p + 8.0  # braking distance at most, not the rest of the move
        assert axis.state is AxisState.IDLE

    run(scenario)


def test_a_second_move_while_moving_is_rejected() -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, _ = sim_rail(clock)
        await axis.home()
        task = asyncio.create_task(axis.move_to(60.0))
        await clock.sleep(0.2)
        with pytest.raises(MoveRejected, match="rail axis is already moving; stop it first"):
            await axis.move_to(-60.0)
        await task

    run(scenario)


class _HaltFailsDriver:
    """Wraps a sim drive whose halt raises, to check aclose still de-energises."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.native_homing = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    async def halt(self) -> None:
        raise DriveError("halt: bus error")


def test_aclose_de_energises_even_when_halt_fails() -> None:
    async def scenario(clock: VirtualClock) -> None:
        axis, sim = sim_rail(clock)
        await axis.home()
        assert sim.energised
        axis._driver = _HaltFailsDriver(sim)
        with capture_logs() as logs:
            await axis.aclose()
        assert not sim.energised
        assert [e["event"] for e in logs] == ["halt_failed_on_close", "closed"]

    run(scenario)


def test_axis_repr_shows_state() -> None:
    async def scenario(clock: VirtualClock) -> str:
        axis, _ = sim_rail(clock)
        await axis.home()
        return repr(axis)

    assert re.fullmatch(
        r"RailAxis\(name='rail', state=in_position, position=-?0\.0\d\d deg, homed=True\)", run(scenario)
    )


def test_sim_refuses_bad_parameters() -> None:
    clock = VirtualClock()
    _, sim = sim_rail(clock)
    with pytest.raises(ValueError, match=r"^sim rail: inject after = -1.0 must be >= 0$"):
        sim.inject(SimFault.STALL, after=-1.0)
    with pytest.raises(ValueError, match=r"^sim rail: slow_factor = 1.5 must be between 0 and 1$"):
        sim.inject(SimFault.TIMEOUT, slow_factor=1.5)
    with pytest.raises(
        ConfigError, match=r"^sim rail: start position 120.0 is not between the limit switches"
    ):
        sim_rail(clock, sim=SimSection(start_deg=120.0))
    with pytest.raises(ConfigError, match=r"^sim lift: position_noise = nan must be a finite number >= 0$"):
        SimAxisDriver(
            "lift",
            clock=clock,
            home_switch_at=-3.0,
            home_direction=-1,
            limit_min_at=-10.0,
            limit_max_at=310.0,
            position_noise=math.nan,
        )


def test_sim_runs_are_reproducible_for_a_seed() -> None:
    async def trace(clock: VirtualClock) -> list[float]:
        axis, _ = sim_rail(clock, sim=SimSection(seed=7, position_noise_deg=0.02))
        await axis.home()
        out = []
        for target in (-60.0, 60.0):
            out.append(await axis.move_to(target))
        return out

    assert run(trace) == run(trace)
