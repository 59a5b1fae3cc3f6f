"""Fakes for tests and the simulated station, shipped as gpiozero ships MockFactory.

`MemoryFieldbus` is a complete `Fieldbus`: it records what the controller published and lets a test
inject events.  `MemoryEndpoint` is the same thing seen from the hub's side.  `SimulatedPlc` is the
warehouse PLC on the other end of the Modbus server.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

from edge.fieldbus.base import (
    EventSink,
    FieldbusError,
    FieldbusEvent,
    Result,
    ResultAcknowledged,
    StationStatus,
    check_tracking_id,
)
from edge.fieldbus.handshake import Ack, Handshake, Publish
from edge.fieldbus.registers import (
    BY_NAME,
    REGISTERS,
    RESULT_BLOCK_COUNT,
    RESULT_BLOCK_START,
    TRIGGER_COMMAND,
    StatusBit,
    WordOrder,
    value_from_words,
    words_from_32,
)
from edge.log import RepeatLimiter, get_logger
from edge.packml import Command

log = get_logger("fieldbus.sim")
T = TypeVar("T")

#: The simulated PLC's reconnect delays: the first, and the longest it doubles up to (seconds).
RECONNECT_INITIAL_S = 0.5
RECONNECT_MAX_S = 5.0
STOP_WAIT_S = 3.0  # how long a close waits for a request on the wire to be answered


class MemoryFieldbus:
    """A `Fieldbus` with no network: published results pass through the same handshake as Modbus."""

    def __init__(self, max_queued: int = 16) -> None:
        self.results: list[Result] = []
        self.statuses: list[StationStatus] = []
        self.handshake = Handshake(max_queued)
        self._events: asyncio.Queue[FieldbusEvent] = asyncio.Queue()

    def __repr__(self) -> str:
        return f"<MemoryFieldbus results={len(self.results)} {self.handshake!r}>"

    async def publish_result(self, result: Result) -> None:
        self.handshake.handle(Publish(result))
        self.results.append(result)

    async def set_status(self, status: StationStatus) -> None:
        self.statuses.append(status)

    def inject(self, event: FieldbusEvent) -> None:
        """Deliver an event as if a peer had sent it; an ack also advances the handshake."""
        if isinstance(event, ResultAcknowledged):
            self.handshake.handle(Ack(event.sequence))
        self._events.put_nowait(event)

    @property
    def status(self) -> StationStatus | None:
        return self.statuses[-1] if self.statuses else None

    async def events(self) -> AsyncIterator[FieldbusEvent]:
        while True:
            yield await self._events.get()


class MemoryEndpoint:
    """A `FieldbusEndpoint` that records what the hub showed it and can emit events into the hub."""

    def __init__(self, name: str = "memory") -> None:
        self.name = name
        self.results: list[Result] = []
        self.statuses: list[StationStatus] = []
        self.started = False
        self.closed = False
        self._sink: EventSink | None = None

    async def start(self, sink: EventSink) -> None:
        self._sink = sink
        self.started = True

    async def show_result(self, result: Result) -> None:
        self.results.append(result)

    async def show_status(self, status: StationStatus) -> None:
        self.statuses.append(status)

    def emit(self, event: FieldbusEvent) -> None:
        if self._sink is None:
            raise RuntimeError(f"endpoint {self.name} is not started")
        self._sink(event)

    async def aclose(self) -> None:
        self.closed = True


class SimulatedPlc:
    """The warehouse PLC for the simulated station: polls the edge's Modbus server as a real PLC
    program would, acknowledges every valid result, counts its own heartbeat, and can send commands.

    Without it a simulated station's handshake queue would fill after a few bags, because nobody
    would acknowledge.  It is a pymodbus client, so it also exercises the server end to end.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        word_order: WordOrder = "ABCD",
        poll_interval_s: float = 0.1,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        conveyor_running: Callable[[], bool] | None = None,
        hold: Callable[[], contextlib.AbstractContextManager[None]] | None = None,
    ) -> None:
        self.host, self.port = host, port
        # Entered around each connect: on a virtual clock (`edge.clock.hold_time`) time stands still
        # while the socket opens, as for every request of a scan.
        self._hold = hold or contextlib.nullcontext
        # The line's conveyor state, written with the heartbeat each scan (None: heartbeat only).
        self.conveyor_running = conveyor_running
        self.word_order: WordOrder = word_order
        self.poll_interval_s = poll_interval_s
        self._sleep = sleep
        self.received: list[dict[str, float]] = []
        self.repeats_seen = 0  # a result shown again after its ack (a station restarted): acked again
        self.words: list[int] | None = None  # the result block as the last scan read it
        #: (wall time, ms) of each result-block read, when a bench sets it to a list.
        self.read_ms: list[tuple[float, float]] | None = None
        self._was_valid = False
        self.heartbeat = 0
        self._client: Any = None
        self._task: asyncio.Task[None] | None = None
        self._busy = asyncio.Lock()  # one request at a time, from the scan loop or a command
        self._backoff_s = RECONNECT_INITIAL_S
        self.reconnects = 0  # links re-established after a drop
        self.repeats = RepeatLimiter(every_s=10.0)

    def __repr__(self) -> str:
        return f"<SimulatedPlc {self.host}:{self.port} received={len(self.received)}>"

    def _new_client(self) -> Any:
        from pymodbus.client import AsyncModbusTcpClient

        return AsyncModbusTcpClient(self.host, port=self.port, timeout=2, retries=0, reconnect_delay=0)

    async def connect(self) -> bool:
        """Open the link without starting the scan loop (a caller that scans itself); whether it is up."""
        if self._client is not None and self._client.connected:
            return True
        if self._client is not None:
            self._client.close()
        self._client = self._new_client()
        try:
            with self._hold():
                return bool(await self._client.connect())
        except Exception:  # pymodbus's own types for a refused connection
            return False

    async def start(self) -> None:
        self._client = self._new_client()
        with self._hold():
            up = await self._client.connect()
        if not up:
            raise FieldbusError(f"simulated PLC cannot reach the edge at {self.host}:{self.port}")
        self._task = asyncio.create_task(self._run(), name="simulated PLC")

    async def scan(self) -> bool:
        """One PLC scan (`poll_once`); a failed one (the server dropped us, or is gone) closes the
        link and reconnects after a back-off that doubles up to `RECONNECT_MAX_S`; the failure and
        the reconnect are each logged at once, then at most every 10 s.  Returns whether the scan
        went through."""
        try:
            await self.poll_once()
        except Exception as exc:  # pymodbus raises its own types for a dropped link
            await self.reconnect(f"{type(exc).__name__}: {exc}")
            return False
        return True

    async def reconnect(self, error: str) -> bool:
        """Close the link, wait the back-off, and connect again; returns whether it is back."""
        self.repeats.log(log, "warning", "sim_plc_poll_failed", error=error, retry_in_s=self._backoff_s)
        if self._client is not None:
            self._client.close()
        await self._sleep(self._backoff_s)
        self._client = self._new_client()
        try:
            with self._hold():
                ok = bool(await self._client.connect())
        except Exception:  # as above: pymodbus's own types
            ok = False
        if not ok:
            self._backoff_s = min(self._backoff_s * 2, RECONNECT_MAX_S)
            return False
        # Not cleared: a link dropped again and again (an idle timeout) stays one line per 10 s.
        failed = self.repeats.held_back("sim_plc_poll_failed")
        self._backoff_s = RECONNECT_INITIAL_S
        self.reconnects += 1
        self.repeats.log(
            log, "info", "sim_plc_reconnected", host=self.host, port=self.port, failures_not_logged=failed
        )
        return True

    async def aclose(self) -> None:
        if self._task is not None:
            # Between requests, not in one: a request cancelled on the wire leaves its reply to arrive
            # unasked, which pymodbus logs as an error ("received pdu without a corresponding request").
            held = False
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(STOP_WAIT_S):
                    held = await self._busy.acquire()
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
            if held:
                self._busy.release()
        if self._client is not None:
            self._client.close()
            self._client = None

    async def _write(self, name: str, value: int) -> None:
        rr = await whole_request(self._client.write_register(BY_NAME[name].address, value))
        if rr.isError():
            raise FieldbusError(f"simulated PLC: writing {name} refused with exception {rr.exception_code}")

    async def send_command(self, command: Command) -> None:
        async with self._busy:
            await self._write("command", int(command))

    async def trigger(self, tracking_id: int = 0) -> None:
        """Report a bag at the station, as the PLC's conveyor logic would, with the PLC's own ID
        for it (0: none) written just before the trigger."""
        async with self._busy:
            await self._trigger(tracking_id)

    async def _trigger(self, tracking_id: int) -> None:
        if tracking_id:
            words = words_from_32(check_tracking_id(tracking_id, "simulated PLC"), "uint32", self.word_order)
            # Not one FC16 over 100..105: that would rewrite the conveyor word and so refresh it.
            rr = await whole_request(self._client.write_registers(BY_NAME["plc_tracking_id"].address, words))
            if rr.isError():
                raise FieldbusError(f"simulated PLC: writing plc_tracking_id refused ({rr.exception_code})")
        await self._write("command", TRIGGER_COMMAND)

    async def poll_once(self) -> None:
        """One scan: read the result block, ack a new result, write the heartbeat (and conveyor)."""
        async with self._busy:
            await self._poll()

    async def _poll(self) -> None:
        t0 = time.perf_counter()
        rr = await whole_request(
            self._client.read_holding_registers(RESULT_BLOCK_START, count=RESULT_BLOCK_COUNT)
        )
        if self.read_ms is not None:
            self.read_ms.append((time.time(), (time.perf_counter() - t0) * 1000.0))
        if rr.isError():
            raise FieldbusError(f"simulated PLC: reading results refused with exception {rr.exception_code}")
        words = list(rr.registers)
        self.words = words
        valid = bool(words[BY_NAME["status_bits"].address] >> StatusBit.RESULT_VALID & 1)
        seq = words[BY_NAME["sequence"].address]
        shown_again = valid and not self._was_valid and any(v["sequence"] == seq for v in self.received)
        self._was_valid = valid
        if shown_again:
            # The register map's rule: a repeated sequence is a repeat, not a new bag; ack it again.
            self.repeats_seen += 1
            log.info("sim_plc_repeat", sequence=seq)
            await self._write("ack_sequence", seq)
        elif valid and (not self.received or self.received[-1]["sequence"] != seq):
            values: dict[str, float] = {}
            for reg in REGISTERS:
                if reg.table == "holding" and reg.access == "r":
                    raw = value_from_words(
                        words[reg.address : reg.address + reg.width], reg.type, self.word_order
                    )
                    values[reg.name] = raw / reg.scale if reg.scale != 1 else raw
            self.received.append(values)
            # What the PLC read, as a line a test or an integrator can set beside the journal.
            log.info(
                "sim_plc_result",
                sequence=seq,
                status=int(values.get("result_status", 0)),
                length_mm=values.get("length_mm"),
                width_mm=values.get("width_mm"),
                height_mm=values.get("height_mm"),
            )
            await self._write("ack_sequence", seq)
        self.heartbeat = (self.heartbeat + 1) & 0xFFFF
        if self.conveyor_running is None:
            await self._write("plc_heartbeat", self.heartbeat)
            return
        # One FC16 for heartbeat and conveyor state, as the register map asks of a real PLC.
        words = [self.heartbeat, int(self.conveyor_running())]
        rr = await whole_request(self._client.write_registers(BY_NAME["plc_heartbeat"].address, words))
        if rr.isError():
            raise FieldbusError(
                f"simulated PLC: writing plc_heartbeat/plc_conveyor_running refused with "
                f"exception {rr.exception_code}"
            )

    async def _run(self) -> None:
        while True:
            if await self.scan():
                await self._sleep(self.poll_interval_s)


async def whole_request(request: Awaitable[T]) -> T:
    """Await a Modbus request to its reply even when the caller is cancelled (the line's task, at the
    end of a run): a request cancelled on the wire leaves its reply to arrive unasked, which pymodbus
    logs as an error ("received pdu without a corresponding request").  The client's own timeout
    bounds the wait; the cancellation is raised once the request is over."""
    task = asyncio.ensure_future(request)
    try:
        return await asyncio.shield(task)
    except asyncio.CancelledError:
        with contextlib.suppress(Exception, asyncio.CancelledError):
            await task
        raise
