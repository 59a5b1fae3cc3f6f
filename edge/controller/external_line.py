"""A warehouse line run as a PLC program outside the station: the PLC that `edge run --sim
--external-plc` waits for, played by a bench (`edge bench soak --storms`) or a test.

It is `SimulatedPlc` (pymodbus, the register map's scan: result block read, heartbeat and conveyor
word written in one FC16, every new result acked, a repeated sequence acked again as a repeat) with
the line's logic and an operator around it, as a PLC program would have them (each scan a fresh
link if the last one failed: a station restarting):

* operator: Reset in Stopped and Complete, Start in Idle, Clear in Aborted, Unhold in Held,
  Unsuspend in Suspended, at most one command a second;
* a bag: when the station is in Execute, ready, and shows no result, run the conveyor for
  ``transport_s``, stop it, wait ``settle_s``, write the trigger, and wait for the bag's result
  (a trigger not taken is written again, `_deliver`);
* ``burst``: each trigger written that many times back to back (a trigger storm; the station must
  take one and refuse the rest, `arrivals_refused`).

Nothing here reads the station's journal: what the line knows is what a PLC sees in the registers.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from edge.fieldbus.registers import BY_NAME, StatusBit
from edge.fieldbus.sim import SimulatedPlc
from edge.log import get_logger
from edge.packml import Command, State

log = get_logger("external_line")

#: The operator's answer to each state that waits for one.
OPERATOR: dict[State, Command] = {
    State.STOPPED: Command.RESET,
    State.COMPLETE: Command.RESET,
    State.IDLE: Command.START,
    State.ABORTED: Command.CLEAR,
    State.HELD: Command.UNHOLD,
    State.SUSPENDED: Command.UNSUSPEND,
}


@dataclass
class LineCounts:
    delivered: int = 0  # bags the conveyor brought and triggered (what the line meant to send)
    triggers_written: int = 0  # trigger writes, bursts included
    retriggers: int = 0  # triggers written again after `retrigger_s` without being taken
    commands: dict[str, int] = field(default_factory=dict)
    link_errors: int = 0


class ExternalLine:
    """Run ``bags`` bags through the station at ``host:port``; `run` returns when each has a result."""

    def __init__(
        self,
        host: str,
        port: int,
        *,
        bags: int,
        scan_s: float = 0.05,
        transport_s: float = 1.0,
        settle_s: float = 0.3,
        burst: int = 1,
        retrigger_s: float = 3.0,
        on_result: Callable[[int], None] | None = None,
    ) -> None:
        self.bags = bags
        self.scan_s = scan_s
        self.transport_s = transport_s
        self.settle_s = settle_s
        self.burst = burst
        self.retrigger_s = retrigger_s
        self.on_result = on_result
        self.conveyor_running = False
        self.plc = SimulatedPlc(
            host, port, poll_interval_s=scan_s, conveyor_running=lambda: self.conveyor_running
        )
        self.plc.read_ms = []
        self.counts = LineCounts()
        self._last_command_t = 0.0
        self._linked = False

    @property
    def results(self) -> list[dict[str, float]]:
        return self.plc.received

    def word(self, name: str) -> int:
        """Register ``name`` of the result block as the last scan read it (0 before the first)."""
        w = self.plc.words
        return 0 if w is None else w[BY_NAME[name].address]

    def bit(self, bit: int) -> bool:
        """`StatusBit` ``bit`` as the last scan read it (False before the first)."""
        return bool(self.word("status_bits") >> bit & 1)

    async def _scan(self) -> bool:
        """One scan; after a failed one (the station is gone or restarting) the link is rebuilt."""
        if not self._linked:
            self._linked = await self.plc.connect()
            if not self._linked:
                self.counts.link_errors += 1
                return False
        ok = await self.plc.scan()  # a failed scan reconnects itself, after a back-off
        if not ok:
            self.counts.link_errors += 1
        return ok and self.plc.words is not None

    async def _scans(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            await self._scan()
            await asyncio.sleep(self.scan_s)

    async def _operate(self) -> None:
        try:
            state = State(self.word("packml_state"))
        except ValueError:
            return
        command = OPERATOR.get(state)
        if command is None or time.monotonic() - self._last_command_t < 1.0:
            return
        self._last_command_t = time.monotonic()
        self.counts.commands[command.name.lower()] = self.counts.commands.get(command.name.lower(), 0) + 1
        log.info("external_plc_command", command=command.name, state=state.name)
        try:
            await self.plc.send_command(command)
        except Exception:  # a station gone mid-write (pymodbus's own types): the next scan reconnects
            self.counts.link_errors += 1

    def _ready_for_a_bag(self) -> bool:
        return (
            self.word("packml_state") == State.EXECUTE
            and self.bit(StatusBit.READY)
            and not self.bit(StatusBit.RESULT_VALID)
        )

    async def run(self) -> None:
        while not await self._scan():  # the station may still be starting
            await asyncio.sleep(0.2)
        while len(self.results) < self.bags:
            await self._scan()
            if self.plc.words is None:
                await asyncio.sleep(self.scan_s)
                continue
            await self._operate()
            if self.counts.delivered < self.bags and self._ready_for_a_bag():
                await self._deliver()
            await asyncio.sleep(self.scan_s)
        log.info("external_plc_done", results=len(self.results), repeats=self.plc.repeats_seen)

    async def _deliver(self) -> None:
        """Bring a bag, trigger it, and scan (operating: a fault mid-bag needs the operator) until its
        result.  A trigger the station did not take (it stayed ready, with no new result, for
        ``retrigger_s``: refused within its debounce, or lost with a station that was killed before
        it journalled the arrival) is written again, as a PLC program would."""
        self.conveyor_running = True
        await self._scans(self.transport_s)
        self.conveyor_running = False
        await self._scans(self.settle_s)
        have = len(self.results)
        self.counts.delivered += 1
        await self._trigger()
        idle_since: float | None = None
        while len(self.results) == have:
            await asyncio.sleep(self.scan_s)
            if not await self._scan():
                idle_since = None
                continue
            await self._operate()
            if not self._ready_for_a_bag():
                idle_since = None
            elif idle_since is None:
                idle_since = time.monotonic()
            elif time.monotonic() - idle_since >= self.retrigger_s:
                self.counts.retriggers += 1
                await self._trigger()
                idle_since = None
        if self.on_result is not None:
            self.on_result(int(self.results[-1]["sequence"]))

    async def _trigger(self) -> None:
        for _ in range(self.burst):
            try:
                await self.plc.trigger()
            except Exception:  # as in `_operate`; a trigger not taken is written again (`_deliver`)
                self.counts.link_errors += 1
                return
            self.counts.triggers_written += 1

    async def aclose(self) -> None:
        await self.plc.aclose()


__all__ = ["OPERATOR", "ExternalLine", "LineCounts"]
