"""PackML in the station: commands applied in order, and each acting state's work carried out.

What each acting state does is the table `edge.packml.ACTING_WORK`; here is only how (home the rig,
stop it, trip it, reset the interlock latch, wait for the bag under way).  A work that fails aborts
(`edge.packml.on_work_failed`).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from edge.clock import Clock
from edge.controller.sequencer import CycleSequencer
from edge.faults import FaultCode
from edge.fieldbus.base import CommandOutcome
from edge.log import RepeatLimiter, get_logger
from edge.motion.errors import MotionRefused
from edge.motion.rig import Rig
from edge.packml import (
    ACTING_WORK,
    Command,
    CommandRefusal,
    IllegalCommand,
    MoveKind,
    PackMLMachine,
    State,
    Transition,
    Work,
    check_move,
    on_work_failed,
)
from edge.safety.interlock import ResetRefused
from edge.safety.supervisor import SafetySupervisor

log = get_logger("station")


async def trip_rig(rig: Rig, why: str) -> None:
    """Halt and de-energise every axis at once (each one even if another's trip fails)."""
    for axis in rig.axes:
        try:
            await axis.trip(FaultCode.NONE, why)
        except Exception as exc:  # every axis gets its stop even if one fails
            log.error("rig_stop_failed", axis=axis.name, error=str(exc))


@dataclass(frozen=True)
class WorkFailed:
    """An acting state whose work failed (and so aborted), and why."""

    state: State
    reason: str


class PackMLRunner:
    """Feeds commands to the pure `PackMLMachine` and runs the acting states' work."""

    def __init__(
        self,
        *,
        machine: PackMLMachine,
        sequencer: CycleSequencer,
        supervisor: SafetySupervisor,
        rig: Rig,
        clock: Clock,
    ) -> None:
        self.machine = machine
        self.sequencer = sequencer
        self.supervisor = supervisor
        self.rig = rig
        self.clock = clock
        self._commands: asyncio.Queue[tuple[Command, str]] = asyncio.Queue()
        self.last_outcome: CommandOutcome | None = None  # the newest peer command's verdict, for the buses
        self.acting: asyncio.Task[None] | None = None
        self.last_failure: WorkFailed | None = None  # the last acting state whose work failed
        self._why = ""
        # A PLC (or the simulated operator) that retries a refused command every scan: its first
        # refusal at once, then one line per 10 s with the count held back, not one per retry.
        self._repeats = RepeatLimiter()
        self.refuse_reset: Callable[[], str | None] = lambda: None
        """Why Clear and Reset must not clear the latch now although its inputs hold (the disk)."""

    def __repr__(self) -> str:
        return f"<PackMLRunner {self.machine!r} queued={self._commands.qsize()}>"

    def submit(self, cmd: Command, source: str) -> None:
        """Queue a command from the buses; `run` applies them in order."""
        self._commands.put_nowait((cmd, source))

    async def run(self) -> None:
        while True:
            cmd, source = await self._commands.get()
            self.judge(cmd, source)

    def judge(self, cmd: Command, source: str) -> bool:
        """`command`, returning whether it was legal instead of raising."""
        try:
            self.command(cmd, source)
        except IllegalCommand:
            return False
        return True

    def command(self, cmd: Command, source: str) -> Transition:
        """A peer's command (a bus's, the CLI's): `apply` it, raising the machine's `IllegalCommand`
        (logged) when it is not legal, and keep its verdict in `last_outcome`, which the buses show."""
        try:
            tr = self._transition(cmd, source)
        except IllegalCommand as exc:
            self._keep(cmd, exc.refusal, source)
            raise
        self._keep(cmd, CommandRefusal.NONE, source)
        return tr

    def _keep(self, cmd: Command, why: CommandRefusal, source: str) -> None:
        serial = self.last_outcome.serial + 1 if self.last_outcome else 1
        self.last_outcome = CommandOutcome(serial, int(cmd), why, source)

    def apply(self, cmd: Command, source: str) -> bool:
        """The station's own command (e.g. an abort on fault): applied now, the work of the state it
        leads to started; returns whether it was legal.  Its verdict is not kept for the buses."""
        try:
            self._transition(cmd, source)
        except IllegalCommand:
            return False
        return True

    def _transition(self, cmd: Command, source: str) -> Transition:
        before = self.machine.state
        try:
            tr = self.machine.command(cmd)
        except IllegalCommand as exc:
            self._repeats.log(
                log, "warning", "command_refused", key=f"{cmd.name}/{source}/{exc}",
                command=cmd.name, source=source, reason=str(exc),
            )  # fmt: skip
            raise
        log.info("packml_state", state=tr.target.name, previous=before.name, command=cmd.name, source=source)
        self._enter(tr.target)
        return tr

    async def settle(self) -> State:
        """Wait until no acting state's work runs (the machine waits, or runs Execute's cycle)."""
        while (task := self.acting) is not None and not task.done():
            await asyncio.wait({task})  # never cancels the work, even if this wait is cancelled
        return self.machine.state

    def _enter(self, state: State) -> None:
        work = ACTING_WORK.get(state)
        if work is None:  # a wait state, or Execute (whose work is the cycle)
            return
        previous = self.acting
        self.acting = asyncio.ensure_future(self._act(state, self._work()[work], previous))
        self.acting.set_name(f"packml {state.name.lower()}")

    async def _act(
        self, state: State, work: Callable[[], Awaitable[bool]], previous: asyncio.Task[None] | None
    ) -> None:
        if previous is not None and not previous.done():
            previous.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await previous
        self._why = "its work did not complete"
        try:
            done = await work()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self._why = f"{type(exc).__name__}: {exc}"
            log.error("packml_work_failed", state=state.name, error=self._why)
            done = False
        if self.machine.state is not state:
            return
        if not done:
            self.last_failure = WorkFailed(state, self._why)
        if done:
            tr = self.machine.state_complete()
            log.info("packml_state", state=tr.target.name, previous=state.name, command="StateComplete")
            self._enter(tr.target)
        elif (then := on_work_failed(state)) is not None:
            self.apply(then, "station")

    def _work(self) -> dict[Work, Callable[[], Awaitable[bool]]]:
        """How the shell does each kind of acting-state work (`edge.packml.ACTING_WORK`)."""
        return {
            Work.NOTHING: self._nothing,
            Work.RESET_AND_HOME: self._resetting,
            Work.STOP_RIG: self._stopping,
            Work.TRIP_RIG: self._aborting,
            Work.CLEAR_LATCH: self._clearing,
            Work.FINISH_CYCLE: self._until_cycle_idle,
        }

    async def _nothing(self) -> bool:
        return True

    async def _resetting(self) -> bool:
        """Reset: clear the latch (refused while its cause is present), then home the rig."""
        try:
            self._check_reset("reset")
            await self.supervisor.reset()
        except MotionRefused as exc:
            log.warning("reset_refused", reason=str(exc))
            self._why = str(exc)
            return False
        check_move(self.machine.mode, self.machine.state, MoveKind.HOME)
        log.info("homing_for_reset")
        await self.rig.rail.home()
        if self.rig.lift is not None:
            await self.rig.lift.home()
        return True

    async def _stopping(self) -> bool:
        await self.rig.stop()
        await self._until_cycle_idle()
        return True

    async def _aborting(self) -> bool:
        await trip_rig(self.rig, "PackML Abort")
        return True

    def _check_reset(self, what: str) -> None:
        why = self.refuse_reset()
        if why is not None:
            raise ResetRefused(f"{what} refused: {why}", FaultCode.STATE_DIR_FULL, why)

    async def _clearing(self) -> bool:
        try:
            self._check_reset("clear")
            await self.supervisor.reset()
        except MotionRefused as exc:
            self._repeats.log(log, "warning", "clear_refused", key=str(exc), reason=str(exc))
            self._why = str(exc)
            return False
        return True

    async def _until_cycle_idle(self) -> bool:
        while self.sequencer.busy:
            await self.clock.sleep(0.05)
        return True


__all__ = ["PackMLRunner", "WorkFailed", "trip_rig"]
