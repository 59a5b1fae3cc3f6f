"""The axis interface, and the motion logic every driver shares.

Two layers, gpiozero-style:

* `AxisDriver` is what a back-end implements (``sim``, ``gpio-stepper``, ``plc-axis``): start a
  move, halt, read the drive's status, energise and de-energise.  Drivers know nothing about soft
  limits, timeouts, stalls, settling or interlocks.
* `Axis` (with `RailAxis` for the rail angle and `LiftAxis` for the height) is what the station
  controller uses, and holds every rule once: target validation and soft limits, the move timeout
  from distance, speed and margin, stall detection, the settle time before a capture, the homing
  sequence, fault latching, and asking the `MotionGate` (the interlocks, `edge.safety`) before and
  throughout every motion.  Any fault de-energises the drive; `aclose()` always does.

What the station controller calls::

    rail = rig.rail                                   # from edge.motion.drivers.open_rig(...)
    await rail.home()                                 # in Resetting; moves to the park angle after
    await rail.move_to(-60.0)                         # returns when in position *and* settled
    assert rail.ready_for_capture
    await rail.stop()                                 # any time, from any task; move_to raises MotionStopped
    rail.state, rail.position_deg, rail.fault         # for PackTags / OPC UA
    await rail.clear_fault()                          # part of the explicit reset; never moves
    await rig.aclose()                                # de-energises every axis, even on error

`move_to` raises `MoveRejected` (bad target: NaN, outside soft limits, not homed, axis busy),
`MotionRefused` (an interlock is open), `MotionStopped` (stopped on request or by an interlock
trip) or `AxisFault` (stall, timeout, lost home, limit switch, drive fault; latched until
`clear_fault`).  `MotionStopped` is raised as soon as the halt is commanded; the drive may still be
braking, and the next command waits for it to come to rest.  Unit-mode rules (which kinds of move
PackML allows in which state, `edge.packml.check_move`) are the controller's to check before calling.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from typing import NoReturn, ParamSpec, TypeVar

from edge.clock import Clock
from edge.faults import FaultCode
from edge.log import get_logger
from edge.motion.driver import AxisDriver, AxisState, AxisTuning, DriveStatus, RegisterAccess
from edge.motion.errors import (
    AxisFault,
    DriveError,
    MotionError,
    MotionRefused,
    MotionStopped,
    MoveRejected,
)
from edge.motion.profile import stopping_distance
from edge.motion.watch import MoveWatch, SettleWatch, drive_fault
from edge.packml import MoveKind
from edge.typing import MotionGate

__all__ = [
    "Axis",
    "AxisDriver",
    "AxisFault",
    "AxisState",
    "AxisTuning",
    "DriveError",
    "DriveStatus",
    "MotionError",
    "MotionGate",
    "MotionRefused",
    "MotionStopped",
    "MoveRejected",
    "RegisterAccess",
]

log = get_logger("motion")

_P = ParamSpec("_P")
_T = TypeVar("_T")


class Axis:
    """One axis with every shared motion rule; see the module docstring for the contract."""

    unit = "units"

    def __init__(
        self, name: str, driver: AxisDriver, tuning: AxisTuning, *, clock: Clock, gate: MotionGate
    ) -> None:
        self.name = name
        self._driver = driver
        self.tuning = tuning
        self._clock = clock
        self._gate = gate
        self._state = AxisState.IDLE
        self._position = math.nan
        self._target: float | None = None
        self._homed = False
        self._fault: AxisFault | None = None
        self._stop_requested = False
        self._stop_reason = ""
        self._busy = False
        self._closed = False
        self._log = log.bind(axis=name)

    # -- what the controller reads --------------------------------------------------------------

    @property
    def state(self) -> AxisState:
        return self._state

    @property
    def position(self) -> float:
        """Last position read from the drive (NaN before the first reading)."""
        return self._position

    @property
    def homed(self) -> bool:
        return self._homed

    @property
    def target(self) -> float | None:
        """The target of the last move started (None before the first)."""
        return self._target

    @property
    def fault(self) -> AxisFault | None:
        """The latched fault, if any."""
        return self._fault

    @property
    def moving(self) -> bool:
        return self._state is AxisState.MOVING

    @property
    def ready_for_capture(self) -> bool:
        """In position at the last target and settled for the settle time."""
        return self._state is AxisState.IN_POSITION

    # -- commands -------------------------------------------------------------------------------

    def validate_target(self, target: float) -> float:
        """The target as a float, or `MoveRejected` naming what is wrong with it."""
        if isinstance(target, bool) or not isinstance(target, int | float):
            raise MoveRejected(f"{self.name} target {target!r} is not a number")
        t = float(target)
        if not math.isfinite(t):
            raise MoveRejected(f"{self.name} target {t} {self.unit} is not a finite number")
        lo, hi = self.tuning.soft_min, self.tuning.soft_max
        if not lo <= t <= hi:
            raise MoveRejected(
                f"{self.name} target {t:g} {self.unit} is outside the soft limits {lo:g}..{hi:g} {self.unit}"
            )
        return t

    async def move_to(self, target: float, kind: MoveKind = MoveKind.CAPTURE) -> float:
        """Move to ``target`` and wait until in position and settled; returns the settled position."""
        t = self.validate_target(target)
        if kind is MoveKind.HOME:
            raise MoveRejected(f"{self.name}: use home() for the homing sequence, not move_to")
        self._check_can_start()
        self._busy = True  # reserved: a concurrent command is rejected from here on
        try:
            if self._homed and not (await self._read_status()).homed:
                # e.g. a stepper that was de-energised by a fault: its step count is no longer true
                self._homed = False
                self._log.warning("home_reference_lost_at_rest")
            if not self._homed:
                raise MoveRejected(
                    f"{self.name} axis is not homed; home it before moving to {t:g} {self.unit}"
                )
            self._gate.require_start(self.name, kind)
        except BaseException:
            self._busy = False
            raise
        async with self._motion():
            await self._move_and_settle(t, kind)
        return self._position

    async def home(self) -> float:
        """Run the homing sequence, then move to the park position; returns the parked position."""
        self._check_can_start()
        self._gate.require_start(self.name, MoveKind.HOME)
        async with self._motion():
            self._homed = False
            self._log.info("homing_started")
            if self._driver.native_homing:
                await self._home_native()
            else:
                await self._home_by_switch()
            self._homed = True
            self._log.info("homed", position=round(self._position, 3))
            await self._move_and_settle(self.tuning.park_at, MoveKind.HOME)
        return self._position

    async def stop(self) -> None:
        """Brake to rest now; a running move_to/home raises `MotionStopped`.  Safe from any task."""
        self._request_stop("stop requested")
        try:
            await self._driver.halt()
        except DriveError as exc:
            await self._latch(FaultCode.AXIS_COMMS, f"halt failed: {exc}")
            return
        if not self._busy and self._state is not AxisState.FAULT:
            self._state = AxisState.IDLE
        self._log.info("stop_requested", moving=self._busy)

    async def trip(self, code: FaultCode, cause: str) -> None:
        """Stop at once and de-energise because an interlock dropped (called by the supervisor)."""
        moving = self._busy
        self._request_stop(f"interlock {code.name}: {cause}")
        # A stop with no fault at rest (the station shutting down between bags) is routine; a trip
        # that stops a move, or names a fault, is not.
        routine = code is FaultCode.NONE and not moving
        (self._log.info if routine else self._log.warning)("interlock_trip", code=code.name, cause=cause)
        await self._halt_and_disable()
        if self._state is not AxisState.FAULT:
            self._state = AxisState.IDLE

    async def clear_fault(self) -> None:
        """Clear a latched axis fault (part of the explicit reset).  Never moves the axis."""
        if self._busy:
            raise MoveRejected(f"{self.name} axis is moving; a fault reset is only possible at rest")
        await self._call(self._driver.clear_fault)
        if self._fault is not None:
            self._log.info("fault_cleared", code=self._fault.code.name)
        self._fault = None
        if self._state is AxisState.FAULT:
            self._state = AxisState.IDLE

    async def read_position(self) -> float:
        """Read the drive now and return the position."""
        st = await self._read_status()
        return st.position

    async def aclose(self) -> None:
        """Stop and de-energise; the drive is de-energised even if the graceful stop fails.  Safe to
        call twice (the station closes its rig, and so does the assembly's exit stack)."""
        if self._closed:
            return
        self._closed = True
        self._request_stop("axis closing")
        try:
            await self._driver.halt()
        except Exception as exc:  # the de-energise below must still happen
            self._log.warning("halt_failed_on_close", error=str(exc))
        finally:
            await asyncio.shield(self._driver.aclose())
            self._log.info("closed")

    @property
    def driver(self) -> AxisDriver:
        """The back-end (read-only use; `edge.motion.sim.sim_drive` hands the simulated plant its drive)."""
        return self._driver

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, state={self._state.value}, "
            f"position={self._position:.3f} {self.unit}, homed={self._homed})"
        )

    # -- the shared logic -----------------------------------------------------------------------

    def _request_stop(self, reason: str) -> None:
        if self._busy:
            self._stop_requested = True
            self._stop_reason = reason

    def _check_can_start(self) -> None:
        if self._fault is not None:
            raise MoveRejected(
                f"{self.name} axis has a latched fault ({self._fault.code.name}); reset it first"
            )
        if self._busy:
            raise MoveRejected(f"{self.name} axis is already moving; stop it first")

    def _motion(self) -> _MotionScope:
        return _MotionScope(self)

    async def _wait_at_rest(self, kind: MoveKind) -> DriveStatus:
        """Let a drive that is still braking (after a stop or fault) come to rest before a new move."""
        st = await self._read_status()
        if st.moving:
            st = await self._watch(kind, self.tuning.move_timeout_s(0.0), "coming to rest")
        return st

    async def _move_and_settle(self, target: float, kind: MoveKind) -> None:
        start = await self._wait_at_rest(kind)
        distance = abs(target - start.position)
        timeout_s = self.tuning.move_timeout_s(distance)
        self._target = target
        self._log.info(
            "move_started", target=target, distance=round(distance, 3), timeout_s=round(timeout_s, 3)
        )
        await self._call(self._driver.enable)
        await self._call(self._driver.begin_move, target, self.tuning.speed, self.tuning.accel)
        await self._watch(kind, timeout_s, f"move to {target:g} {self.unit}")
        await self._settle(target, kind)
        self._log.info("in_position", target=target, position=round(self._position, 3))

    async def _settle(self, target: float, kind: MoveKind) -> None:
        """Wait until the position stays within tolerance for settle_s (bounded by the margin;
        `edge.motion.watch.SettleWatch` judges)."""
        tun = self.tuning
        watch = SettleWatch(tun, self.unit, target, self._clock.now() + tun.settle_s + tun.timeout_margin_s)
        while True:
            verdict = watch.check(self._clock.now(), self._position)
            if verdict is True:
                return
            if verdict is not False:
                await self._fail(*verdict)
            await self._clock.sleep(tun.poll_s)
            await self._poll_once(kind)

    async def _watch(
        self, kind: MoveKind, timeout_s: float, what: str, *, until_switch: bool | None = None
    ) -> DriveStatus:
        """Poll until the drive stops (or the home switch reads ``until_switch``); catch stall, timeout."""
        watch = MoveWatch(self.tuning, self.unit, what, self._clock.now(), timeout_s, self._position)
        while True:
            await self._clock.sleep(self.tuning.poll_s)
            st = await self._poll_once(kind)
            if until_switch is not None and st.home_switch is until_switch:
                return st
            if not st.moving:
                return st
            verdict = watch.check(self._clock.now(), st.position)
            if verdict is not None:
                await self._fail(*verdict)

    async def _poll_once(self, kind: MoveKind) -> DriveStatus:
        """One supervision step: stop request, interlocks, then the drive's own state."""
        if self._stop_requested:
            await self._halt_quietly()
            raise MotionStopped(
                f"{self.name} axis stopped at {self._position:.3f} {self.unit} ({self._stop_reason})"
            )
        try:
            self._gate.require_continue(self.name, kind)
        except MotionRefused as exc:
            await self._halt_and_disable()
            raise MotionStopped(f"{self.name} axis stopped by interlock: {exc}") from exc
        st = await self._read_status()
        verdict = drive_fault(st, self.tuning, self._homed, self.unit)
        if verdict is not None:
            await self._fail(*verdict)
        return st

    async def _home_by_switch(self) -> None:
        """Find the home switch's edge: leave the cam, search it, leave it again, approach it slowly.

        Every pass stops on the switch changing, not on a distance, so braking overshoot and a
        power-on position deep inside the cam cannot fool it.
        """
        tun = self.tuning
        d = tun.home_direction
        slow = tun.homing_speed / 4
        st = await self._wait_at_rest(MoveKind.HOME)
        await self._call(self._driver.enable)
        if st.home_switch:
            await self._seek(
                -d, tun.homing_speed, tun.homing_search, want_switch=False, what="leave home switch"
            )
        await self._seek(d, tun.homing_speed, tun.homing_search, want_switch=True, what="home search")
        await self._seek(-d, slow, tun.homing_search, want_switch=False, what="leave home switch")
        await self._move_rest(self._position - d * tun.home_backoff, slow, "home backoff")
        approach = 2 * tun.home_backoff + 2 * stopping_distance(tun.homing_speed, tun.accel)
        found_at, st = await self._seek(d, slow, approach, want_switch=True, what="home approach")
        # The switch closed at found_at; the axis braked a little past it.
        await self._call(self._driver.set_position, tun.home_switch_at + (st.position - found_at))
        await self._read_status()

    async def _seek(
        self, direction: int, speed: float, distance: float, *, want_switch: bool, what: str
    ) -> tuple[float, DriveStatus]:
        """Move until the home switch reads ``want_switch``, then brake to rest: (position seen, status)."""
        start = self._position
        await self._call(self._driver.begin_move, start + direction * distance, speed, self.tuning.accel)
        st = await self._watch(
            MoveKind.HOME, self.tuning.move_timeout_s(distance, speed), what, until_switch=want_switch
        )
        if st.home_switch is not want_switch:
            await self._fail(
                FaultCode.AXIS_HOMING_FAILED,
                f"{what}: home switch did not {'close' if want_switch else 'open'} within {distance:g} "
                f"{self.unit} of {start:.3f} {self.unit}",
            )
        seen_at = st.position
        await self._call(self._driver.halt)
        st = await self._wait_at_rest(MoveKind.HOME)
        return seen_at, st

    async def _move_rest(self, target: float, speed: float, what: str) -> None:
        await self._call(self._driver.begin_move, target, speed, self.tuning.accel)
        await self._watch(
            MoveKind.HOME, self.tuning.move_timeout_s(abs(target - self._position), speed), what
        )

    async def _home_native(self) -> None:
        tun = self.tuning
        await self._wait_at_rest(MoveKind.HOME)
        await self._call(self._driver.enable)
        await self._call(self._driver.begin_home, tun.homing_speed)
        st = await self._watch(
            MoveKind.HOME, tun.move_timeout_s(tun.homing_search, tun.homing_speed), "homing"
        )
        if not st.homed:
            await self._fail(
                FaultCode.AXIS_HOMING_FAILED, "the drive finished homing without a home reference"
            )

    # -- failure handling: every fault ends de-energised ----------------------------------------

    async def _read_status(self) -> DriveStatus:
        st: DriveStatus = await self._call(self._driver.read_status)
        self._position = st.position
        return st

    async def _call(self, fn: Callable[_P, Awaitable[_T]], *args: _P.args, **kwargs: _P.kwargs) -> _T:
        try:
            return await fn(*args, **kwargs)
        except DriveError as exc:
            await self._fail(FaultCode.AXIS_COMMS, str(exc))

    async def _fail(self, code: FaultCode, cause: str) -> NoReturn:
        """Latch a fault, de-energise, raise it."""
        fault = await self._latch(code, cause)
        raise fault

    async def _latch(self, code: FaultCode, cause: str) -> AxisFault:
        fault = AxisFault(self.name, code, cause)
        self._fault = fault
        self._state = AxisState.FAULT
        self._log.error("axis_fault", code=code.name, cause=cause)
        await self._halt_and_disable()
        if code is FaultCode.AXIS_LOST_HOME:
            self._homed = False
        return fault

    async def _halt_quietly(self) -> None:
        try:
            await self._driver.halt()
        except DriveError as exc:
            self._log.warning("halt_failed", error=str(exc))

    async def _halt_and_disable(self) -> None:
        await self._halt_quietly()
        try:
            await asyncio.shield(self._driver.disable())
        except DriveError as exc:
            self._log.error("disable_failed", error=str(exc))
        else:
            self._log.info("de_energised")


class _MotionScope:
    """Marks the axis busy for one command; restores a coherent state however the command ends."""

    def __init__(self, axis: Axis) -> None:
        self._axis = axis

    async def __aenter__(self) -> None:
        a = self._axis
        a._busy = True
        a._stop_requested = False
        a._state = AxisState.MOVING

    async def __aexit__(self, exc_type: object, exc: BaseException | None, tb: object) -> None:
        a = self._axis
        a._busy = False
        a._stop_requested = False
        if a._fault is not None:
            a._state = AxisState.FAULT
        elif exc is None:
            a._state = AxisState.IN_POSITION
        else:
            if isinstance(exc, asyncio.CancelledError):
                await a._halt_quietly()
            a._state = AxisState.IDLE
            if exc_type is not None and not isinstance(exc, MotionError | MoveRejected):
                # an unexpected error mid-motion: fail to motor off
                await a._halt_and_disable()
