"""The station's maintenance API: what the technician's CLI calls (`edge status|home|jog|capture|
unit-mode` and the PackML commands `edge clear|reset|start|...`, through `edge.controller.control`).

Anything that moves the rig needs unit mode Maintenance, an idle rig and the interlocks, on top of
the rules the axes and the supervisor enforce anyway; `maintenance_refusal` is that decision, pure.
A PackML command goes through `PackMLRunner.command`, the path a Modbus or OPC UA command takes,
with the same rules.  Every refusal is a `StationError` whose message the CLI shows as it is (the
CLI adds no prefix of its own), with a hint from `edge.controller.recovery`.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable, Sequence
from pathlib import Path
from typing import Any

from edge.controller.acting import PackMLRunner
from edge.controller.cycle import CycleRunner
from edge.controller.errors import StationError
from edge.controller.recovery import command_hint, mode_change_hint, move_hint, recovery_hint, settled
from edge.controller.sequencer import describe_missing
from edge.controller.views import ViewCapture
from edge.log import get_logger
from edge.motion.errors import MotionError, MoveRejected
from edge.motion.rig import Rig
from edge.packml import (
    Command,
    IllegalCommand,
    IllegalModeChange,
    IllegalMove,
    MoveKind,
    PackMLMachine,
    State,
    UnitMode,
    check_move,
)
from edge.safety.interlock import Permissive
from edge.safety.supervisor import SafetySupervisor
from edge.vision.camera.base import CameraError
from edge.vision.capture import Capture, CaptureFrame, write_capture

log = get_logger("station")


def maintenance_refusal(
    mode: UnitMode,
    state: State,
    kind: MoveKind,
    *,
    busy: bool,
    missing: Callable[[], Sequence[tuple[Permissive, str]]],
) -> StationError | None:
    """Why a maintenance move of ``kind`` may not run now, with what to do next, or ``None``
    (``missing``: the interlocks the move lacks, asked last)."""
    retry = f"`edge {kind.value}`"
    if mode is not UnitMode.MAINTENANCE:
        return StationError(
            f"{kind.value} needs unit mode Maintenance (the station is in {mode.name.title()})",
            move_hint(state, mode, kind),
        )
    if busy:
        return StationError(
            f"{kind.value} refused: the rig is busy",
            f"wait for the move or bag under way (`edge status`: cycle phase), then run {retry} again",
        )
    try:
        check_move(mode, state, kind)
    except IllegalMove as exc:
        return StationError(str(exc), move_hint(state, mode, kind))
    open_now = missing()
    if open_now:
        names = ", ".join(p.value for p, _ in open_now)
        return StationError(
            f"{kind.value} refused: {describe_missing(open_now)}",
            f"make {names} hold (`edge status`: permissives), then run {retry} again",
        )
    return None


def parse_command(name: str) -> Command:
    """A PackML command by name (any case); raises `StationError` naming the known ones."""
    try:
        return Command[name.upper()]
    except KeyError:
        known = ", ".join(c.name.lower() for c in Command)
        raise StationError(f"{name!r} is not a PackML command (known: {known})") from None


def parse_unit_mode(mode: UnitMode | int | str) -> UnitMode | int:
    """A unit mode by name (any case) or number; raises `StationError` for an unknown name."""
    if not isinstance(mode, str):
        return mode
    try:
        return UnitMode[mode.upper()]
    except KeyError:
        raise StationError(f"unit mode {mode!r} is not one of production, maintenance, manual") from None


class StationMaintenance:
    """The maintenance API over the station's machine, cycle, rig and camera."""

    def __init__(
        self,
        *,
        machine: PackMLMachine,
        packml: PackMLRunner,
        cycle: CycleRunner,
        supervisor: SafetySupervisor,
        rig: Rig,
        views: ViewCapture,
        park_deg: float,
        link: Callable[[], dict[str, Any]] | None = None,
        loop: Callable[[], dict[str, Any]] | None = None,
        about: Callable[[], dict[str, Any]] | None = None,
    ) -> None:
        self.machine, self.packml, self.cycle, self.supervisor = machine, packml, cycle, supervisor
        self._about = about  # the PLC link, version, uptime, calibration (`edge.controller.about`)
        self._link = link  # the Sparkplug link's status, when [sparkplug] is on
        self._loop = loop  # the event loop's lag (`edge.controller.loop_lag`)
        self.rig, self.views, self.park_deg = rig, views, park_deg
        self._busy = False
        self._job: dict[str, str] = {}  # the maintenance move under way and its step, for `edge status`

    def __repr__(self) -> str:
        return f"<StationMaintenance {self.machine.mode.name} busy={self._busy}>"

    def status(self) -> dict[str, Any]:
        """Everything a technician asks first, as plain data."""
        sup = self.supervisor.status()
        last = self.cycle.last_result
        return {
            "state": self.machine.state.name.title(),
            "state_number": int(self.machine.state),
            "unit_mode": self.machine.mode.name.title(),
            "unit_mode_number": int(self.machine.mode),
            "cycle_phase": self.cycle.sequencer.phase.value,
            "interlocks": {p.value: p not in {q for q, _ in sup.missing} for p in Permissive},
            "interlocks_missing": {p.value: d for p, d in sup.missing},
            "fault": None
            if sup.latched is None
            else {
                "code": int(sup.latched.code),
                "name": sup.latched.code.name,
                "cause": sup.latched.cause,
            },
            "rig": {
                "angle_deg": self.rig.rail.position_deg,
                "homed": self.rig.homed,
                "state": self.rig.rail.state.value,
            },
            "last_result": None if last is None else last.as_json(),
            "counters": dict(self.cycle.counters),
            "unacknowledged": self.cycle.publisher.pending,
            "sparkplug": {"state": "disabled"} if self._link is None else self._link(),
            "loop": {} if self._loop is None else self._loop(),
            "maintenance": dict(self._job),
            "next": recovery_hint(self.machine.state, self.machine.mode),
            **({} if self._about is None else self._about()),
        }

    def set_unit_mode(self, mode: UnitMode | int | str) -> None:
        """Change the unit mode (only in Stopped, Idle or Aborted); raises `StationError` otherwise."""
        new = parse_unit_mode(mode)
        before = self.machine.mode
        try:
            self.machine.set_mode(new)
        except IllegalModeChange as exc:
            known = new in set(UnitMode)  # an unknown number has no way there
            hint = mode_change_hint(self.machine.state, before, UnitMode(new)) if known else None
            raise StationError(str(exc), hint) from None
        log.info("unit_mode", mode=self.machine.mode.name, previous=before.name)

    async def command(self, name: str) -> dict[str, Any]:
        """Send PackML command ``name`` as the PLC would (`PackMLRunner.command`: same rules, same
        work) and wait until its acting state has ended; returns where the station went.  A command
        whose work fails aborts, as from the PLC; that is a `StationError` too."""
        cmd = parse_command(name)
        before, mode = self.machine.state, self.machine.mode
        self.packml.last_failure = None
        try:
            tr = self.packml.command(cmd, "cli")
        except IllegalCommand as exc:
            raise StationError(str(exc), command_hint(before, mode, cmd)) from None
        expected = settled(tr.target)
        state = await self.packml.settle()
        if state is not expected:
            # Its work failed, or a fault latched meanwhile (the status loop aborts on it): either
            # way the station did not get where the command leads.
            raise StationError(
                f"{cmd.name.lower()}: the station ended in {state.name.title()}, not "
                f"{expected.name.title()} ({self._why_not(tr.target)})",
                f"remove the cause; then {command_hint(state, self.machine.mode, cmd)}",
            )
        log.info("cli_command_done", command=cmd.name, previous=before.name, state=state.name)
        return {"command": cmd.name.title(), "from": before.name.title(), "state": state.name.title()}

    @contextlib.asynccontextmanager
    async def _moving(self, kind: MoveKind) -> AsyncIterator[None]:
        sup = self.supervisor
        refusal = maintenance_refusal(
            self.machine.mode,
            self.machine.state,
            kind,
            busy=self.cycle.sequencer.busy or self._busy,
            missing=lambda: sup.interlock.missing(sup.snapshot(), kind),
        )
        if refusal is not None:
            raise refusal
        self._busy = True
        self._job = {"job": kind.value, "step": "starting"}
        try:
            yield
        except (MotionError, MoveRejected) as exc:
            then = command_hint(State.ABORTED, self.machine.mode, Command.RESET)
            raise StationError(
                f"{kind.value} failed: {exc}",
                f"a latched fault (`edge status`) aborts the station; then {then}",
            ) from exc
        finally:
            self._busy = False
            self._job = {}

    def _why_not(self, acting: State) -> str:
        # A move the interlock stops reports the trip in one of two words (stopped by the trip, or
        # stopped where it was when the permissive dropped): the latched fault is named either way.
        failed = self.packml.last_failure
        latched = self.supervisor.status().latched
        if failed is not None:
            why = f"{failed.state.name.title()} failed: {failed.reason}"
            if latched is None or f"fault {int(latched.code)} ({latched.code.name})" in why:
                return why
            return f"{why}; {latched.describe()}"
        if latched is not None:
            return f"{acting.name.title()} ended by {latched.describe()}"
        return "another command came first"

    def _step(self, job: str, step: str) -> None:
        self._job = {"job": job, "step": step}

    async def home(self) -> float:
        """Home the rig (Maintenance mode only); returns the parked angle."""
        async with self._moving(MoveKind.HOME):
            self._step("home", "homing the rail")
            return await self.rig.rail.home()

    async def jog(self, angle_deg: float) -> float:
        """Move the rail to ``angle_deg`` (Maintenance mode only); returns the settled angle."""
        async with self._moving(MoveKind.JOG):
            self._step("jog", f"moving to {angle_deg:g} deg")
            return await self.rig.rail.move_to(angle_deg, MoveKind.JOG)

    async def capture(self, out_dir: str | Path) -> Path:
        """Record an edge-capture/1 directory at the configured angles (Maintenance mode only)."""
        async with self._moving(MoveKind.JOG):
            frames: list[CaptureFrame] = []
            angles = self.cycle.sequencer.angles_deg
            for n, angle in enumerate(angles, 1):
                self._step("capture", f"view {n}/{len(angles)}: moving to {angle:g} deg")
                await self.rig.rail.move_to(angle, MoveKind.JOG)
                self._step("capture", f"view {n}/{len(angles)}: grabbing at {angle:g} deg")
                try:
                    frame, _img = await self.views.grab_frame(angle)
                except CameraError as exc:
                    raise StationError(f"capture at {angle:g} deg failed: {exc}") from exc
                frames.append(frame)
            self._step("capture", f"parking at {self.park_deg:g} deg")
            await self.rig.rail.move_to(self.park_deg, MoveKind.JOG)
            self._step("capture", "writing the capture")
            return await asyncio.to_thread(write_capture, out_dir, Capture(self.views.intrinsics, frames))


__all__ = ["StationMaintenance", "maintenance_refusal", "parse_command", "parse_unit_mode"]
