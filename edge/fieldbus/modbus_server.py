"""Modbus TCP server: the warehouse PLC polls the edge (the default mode).

Why our own server and not pymodbus's: pymodbus 3.16's `ModbusTcpServer` accepts every peer and
every connection count (its `ModbusProtocol` listener creates a handler per connection with no hook
to refuse one by address or by number), has no idle timeout, and its framer resynchronises on bad
bytes instead of letting us drop the one connection that sent them.  The issue asks for exactly
those four controls, so the server side is this small asyncio shell around the pure
`edge.fieldbus.modbus_pdu` (MBAP limits explicit, FC 1/2/3/4/5/6/15/16/23); pymodbus is the client
in the tests and in client mode.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Awaitable, Callable

from edge.clock import ClockSync, system_clock_sync
from edge.fieldbus.base import (
    BagArrived,
    CommandOutcome,
    CommandReceived,
    EventSink,
    FieldbusError,
    PeerHeartbeat,
    PeerSignal,
    Result,
    ResultAcknowledged,
    StationStatus,
)
from edge.fieldbus.config import ModbusSection
from edge.fieldbus.handshake import Ack, Action, ClearValid, Handshake, Ignored, Publish, Show
from edge.fieldbus.modbus_pdu import (
    MBAP_HEADER_LEN,
    VALID_COMMANDS,
    MalformedFrame,
    RegisterImage,
    Write,
    frame,
    handle_pdu,
    parse_mbap,
    refuse_unit,
)
from edge.fieldbus.modbus_slots import WRITE_FUNCTIONS, Refuse, Slot, make_room, networks, peer_in
from edge.fieldbus.registers import BY_NAME, TRIGGER_COMMAND, ExceptionCode, value_from_words
from edge.log import RepeatLimiter, get_logger
from edge.packml import Command, CommandRefusal

log = get_logger("fieldbus.modbus_server")

Sleep = Callable[[float], Awaitable[None]]


class PlcLink:
    """What server and client mode share: the register image, the handshake, and turning the
    PLC's writes into events."""

    def __init__(self, cfg: ModbusSection, source: str, clock_sync: ClockSync | None = None) -> None:
        self.image = RegisterImage(cfg.word_order)
        self.handshake = Handshake(cfg.max_queued_results)
        self.status = StationStatus()
        self.source = source
        self.clock_sync: ClockSync = clock_sync if clock_sync is not None else system_clock_sync()
        self.clock_synced = False
        self.commands_judged = 0
        self._controller_outcome: CommandOutcome | None = None
        self._sink: EventSink | None = None
        self._last_peer_heartbeat: int | None = None
        #: Hold "result valid" after an ack until the controller says the ack is journalled
        #: (`ack_durable`); set by `FieldbusHub.hold_acks` when a controller journals acks.
        self.hold_acks = False
        self._held: tuple[int, Action] | None = None  # (acknowledged wire sequence, what the ack does)
        self.refresh_clock()

    def attach(self, sink: EventSink) -> None:
        self._sink = sink

    def _emit(
        self, event: CommandReceived | BagArrived | ResultAcknowledged | PeerHeartbeat | PeerSignal
    ) -> None:
        if self._sink is not None:
            self._sink(event)

    def apply(self, action: Action) -> None:
        if isinstance(action, Show):
            self.image.show_result(action.result)
            log.info("result_shown", sequence=action.result.sequence, queued=len(self.handshake.queued))
        elif isinstance(action, ClearValid):
            log.info("result_valid_cleared")
        elif isinstance(action, Ignored):
            log.debug("handshake_ignored", why=action.why)
        self._show_status()

    def _show_status(self) -> None:
        valid = self.handshake.result_valid or self._held is not None
        self.image.show_status(self.status, valid, self.clock_synced)

    def refresh_clock(self) -> None:
        """Ask the clock sync status again (at start, then with every heartbeat tick)."""
        self.clock_synced = self.clock_sync.synced()
        self._show_status()

    def publish(self, result: Result) -> None:
        self.apply(self.handshake.handle(Publish(result)))

    def set_status(self, status: StationStatus) -> None:
        self.status = status
        outcome = status.last_command
        if outcome is not None and outcome != self._controller_outcome:
            self._controller_outcome = outcome
            self._judged(outcome)
        self._show_status()

    def _judged(self, outcome: CommandOutcome) -> None:
        self.commands_judged = (self.commands_judged + 1) & 0xFFFF
        self.image.show_command(outcome, self.commands_judged)

    def refused_value(self, value: int) -> None:
        """A command word the fieldbus refused before the controller saw it (not a command)."""
        log.warning("plc_command_unknown", value=value, source=self.source)
        self._judged(CommandOutcome(0, value, CommandRefusal.UNKNOWN_COMMAND, self.source))

    def take_tracking_id(self) -> int:
        """The tracking ID the PLC wrote for the bag it triggers now; the register reads 0 after."""
        reg = BY_NAME["plc_tracking_id"]
        words = [self.image.holding[reg.address], self.image.holding[reg.address + 1]]
        self.image.holding[reg.address] = self.image.holding[reg.address + 1] = 0
        return int(value_from_words(words, "uint32", self.image.word_order))

    def command(self, value: int, tracking_id: int | None = None) -> None:
        if value == TRIGGER_COMMAND:
            self.arrived(tracking_id)
        elif value in VALID_COMMANDS and value:
            self._emit(CommandReceived(Command(value), self.source))
        elif value:
            self.refused_value(value)

    def arrived(self, tracking_id: int | None = None) -> None:
        """A bag was triggered; its tracking ID is the one given, else the one in the register."""
        tid = self.take_tracking_id() if tracking_id is None else tracking_id
        self._emit(BagArrived(self.source, tid))

    def ack(self, sequence: int) -> None:
        if self._held is not None:
            log.debug("ack_while_held", sequence=sequence, held=self._held[0], why="ack being journalled")
            return
        shown = self.handshake.shown
        action = self.handshake.handle(Ack(sequence))
        if isinstance(action, Ignored) or shown is None:
            self.apply(action)
            return
        self._emit(ResultAcknowledged(shown.sequence, self.source))
        if self.hold_acks:
            # The result stays shown, valid set, until the journal has the ack: a crash before then
            # shows it again after the restart (a repeat, by sequence), a crash after never does.
            self._held = (shown.sequence, action)
            return
        self.apply(action)

    def ack_durable(self, sequence: int) -> None:
        """The controller journalled the ack of wire ``sequence``: now clear valid (or show the next)."""
        held = self._held
        if held is None:
            shown = self.handshake.shown
            if self.handshake.result_valid and shown is not None and shown.sequence == sequence:
                self.apply(self.handshake.handle(Ack(sequence)))  # acked by another route (OPC UA, CLI)
            return
        if held[0] == sequence:
            self._held = None
            self.apply(held[1])

    def peer_heartbeat(self, value: int) -> None:
        if value != self._last_peer_heartbeat:
            self._last_peer_heartbeat = value
            self._emit(PeerHeartbeat(value, self.source))

    def peer_signal(self, name: str, value: int) -> None:
        """Every write counts (not only changes): the write's time is what keeps the value fresh."""
        self._emit(PeerSignal(name, value, self.source))

    def take_writes(self, writes: list[Write]) -> None:
        """React to what the peer wrote; trigger registers read back 0 once taken."""
        for w in writes:
            name = w.register.name
            if name == "command":
                self.image.holding[BY_NAME["command"].address] = 0
                self.command(w.value)
            elif name == "bag_arrived":
                self.image.bits["coil"][BY_NAME["bag_arrived"].address] = False
                if w.value:
                    self.arrived()
            elif name == "ack_sequence":
                self.ack(w.value)
            elif name == "plc_heartbeat":
                self.peer_heartbeat(w.value)
            elif name == "plc_conveyor_running":
                self.peer_signal("conveyor_running", w.value)


class ModbusServer:
    """A `FieldbusEndpoint` serving the register map to the PLC."""

    name = "modbus-server"

    def __init__(
        self, cfg: ModbusSection, *, sleep: Sleep = asyncio.sleep, clock_sync: ClockSync | None = None
    ) -> None:
        self.cfg = cfg
        self._sleep = sleep
        self.link = PlcLink(cfg, source="modbus", clock_sync=clock_sync)
        self._networks = networks(cfg.allow_clients)
        self._write_networks = networks(cfg.writers())
        self._server: asyncio.Server | None = None
        self._connections: set[asyncio.Task[None]] = set()
        self._writers: dict[asyncio.Task[None], asyncio.StreamWriter] = {}
        self._slots: dict[asyncio.Task[None], Slot] = {}
        self._now = time.monotonic
        self._repeats = RepeatLimiter(every_s=10.0)  # refusals a misbehaving peer can repeat in a loop
        self._closing = False
        self._heartbeat_task: asyncio.Task[None] | None = None
        self.port: int = cfg.port

    def __repr__(self) -> str:
        state = "serving" if self._server else "stopped"
        return f"<ModbusServer {self.cfg.bind_host}:{self.port} {state} connections={len(self._connections)}>"

    @property
    def image(self) -> RegisterImage:
        return self.link.image

    @property
    def connection_count(self) -> int:
        return len(self._connections)

    async def start(self, sink: EventSink) -> None:
        self.link.attach(sink)
        try:
            self._server = await asyncio.start_server(self._serve, self.cfg.bind_host, self.cfg.port)
        except OSError as exc:
            raise FieldbusError(
                f"Modbus server cannot listen on {self.cfg.bind_host}:{self.cfg.port}: {exc.strerror}"
            ) from exc
        self.port = self._server.sockets[0].getsockname()[1]
        self._closing = False
        self._heartbeat_task = asyncio.create_task(self._heartbeat(), name="modbus heartbeat")
        log.info("modbus_server_listening", host=self.cfg.bind_host, port=self.port)

    async def aclose(self) -> None:
        if self._heartbeat_task is not None:
            self._heartbeat_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._heartbeat_task
            self._heartbeat_task = None
        if self._server is not None:
            self._closing = True
            self._server.close()
            # Abort the sockets as well as cancelling: on Python 3.11 asyncio.wait_for can swallow a
            # cancel that lands as a read completes, and a PLC scanning every few ms makes that
            # likely; an aborted socket ends the session whatever the read was doing.
            for writer in list(self._writers.values()):
                writer.transport.abort()
            tasks = list(self._connections)
            for task in tasks:
                task.cancel()
            if tasks:
                _, stuck = await asyncio.wait(tasks, timeout=5.0)
                if stuck:
                    log.error("modbus_connections_not_closed", count=len(stuck))
            await self._server.wait_closed()
            self._server = None
            log.info("modbus_server_closed", port=self.port)

    async def show_result(self, result: Result) -> None:
        self.link.publish(result)

    async def show_status(self, status: StationStatus) -> None:
        self.link.set_status(status)

    def hold_acks(self) -> None:
        self.link.hold_acks = True

    async def ack_durable(self, sequence: int) -> None:
        self.link.ack_durable(sequence)

    async def _heartbeat(self) -> None:
        addr = BY_NAME["heartbeat"].address
        while True:
            await self._sleep(self.cfg.heartbeat_period_s)
            self.image.holding[addr] = (self.image.holding[addr] + 1) & 0xFFFF
            self.link.refresh_clock()  # cached: the kernel is asked every few seconds at most

    def allows(self, host: str) -> bool:
        """Whether a peer address is in `allow_clients`."""
        return peer_in(host, self._networks)

    def may_write(self, host: str) -> bool:
        """Whether a peer address is in `write_clients` (the PLC): others may only read."""
        return peer_in(host, self._write_networks)

    def _refuse(self, writer: asyncio.StreamWriter, host: str, why: str) -> None:
        self._repeats.log(log, "warning", "modbus_client_refused", key=host, peer=host, why=why)
        writer.close()

    def _admit(self, task: asyncio.Task[None], writer: asyncio.StreamWriter, host: str) -> bool:
        """Take a slot for the newcomer, evicting an idle connection if the slots are full."""
        now = self._now()
        slot = Slot(host, self.may_write(host), now)
        decision = make_room(
            list(self._slots.values()),
            can_write=slot.can_write,
            max_connections=self.cfg.max_connections,
            now_s=now,
        )
        if isinstance(decision, Refuse):
            self._refuse(writer, host, decision.why)
            return False
        if decision.evict is not None:
            victim = next(t for t, s in self._slots.items() if s is decision.evict)
            log.warning("modbus_client_evicted", peer=decision.evict.peer, why=decision.why, for_peer=host)
            self._writers[victim].transport.abort()
            self._forget(victim)
        self._connections.add(task)
        self._writers[task] = writer
        self._slots[task] = slot
        return True

    def _forget(self, task: asyncio.Task[None]) -> None:
        self._connections.discard(task)
        self._writers.pop(task, None)
        self._slots.pop(task, None)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        host = str(peer[0]) if peer else "?"
        if not self.allows(host):
            self._refuse(writer, host, "not in allow_clients")
            return
        task = asyncio.current_task()
        assert task is not None
        if not self._admit(task, writer, host):
            return
        log.info(
            "modbus_client_connected",
            peer=host,
            writes=self._slots[task].can_write,
            connections=len(self._connections),
        )
        why = "closed by peer"
        try:
            why = await self._session(reader, writer, self._slots[task])
        except asyncio.CancelledError:
            # Only aclose() cancels handlers; asyncio's stream callback would log a re-raised cancel.
            why = "server closing"
        except (ConnectionError, OSError) as exc:
            why = f"connection error: {exc}"
        finally:
            self._forget(task)
            writer.close()
            with contextlib.suppress(Exception, asyncio.CancelledError):
                await writer.wait_closed()
            log.info("modbus_client_disconnected", peer=host, why=why, connections=len(self._connections))

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, slot: Slot) -> str:
        idle = self.cfg.idle_timeout_s
        while not self._closing:
            try:
                async with asyncio.timeout(idle):
                    header = await reader.readexactly(MBAP_HEADER_LEN)
                mbap = parse_mbap(header)
                async with asyncio.timeout(idle):
                    pdu = await reader.readexactly(mbap.pdu_len)
                slot.last_frame_s = self._now()
                refused: str | None
                if not self.cfg.answers_unit(mbap.unit_id):
                    response, writes, refused = refuse_unit(pdu, mbap.unit_id)
                elif pdu and pdu[0] in WRITE_FUNCTIONS and not slot.can_write:
                    response, writes, refused = self._refuse_write(pdu, slot.peer)
                else:
                    response, writes, refused = handle_pdu(pdu, self.image)
            except TimeoutError:
                return f"idle for {idle} s"
            except asyncio.IncompleteReadError as exc:
                return (
                    "closed by peer"
                    if not exc.partial
                    else f"closed mid-frame after {len(exc.partial)} bytes"
                )
            except MalformedFrame as exc:
                self._repeats.log(log, "warning", "modbus_frame_malformed", key=slot.peer, error=str(exc))
                return f"malformed frame: {exc}"
            if refused is not None:
                log.debug("modbus_request_refused", function=pdu[0], exception_code=response[1], why=refused)
                refused_command, self.image.refused_command = self.image.refused_command, None
                if refused_command is not None:
                    self.link.refused_value(refused_command)
            self.link.take_writes(writes)
            writer.write(frame(mbap, response))
            await writer.drain()
        return "server closing"

    def _refuse_write(self, pdu: bytes, host: str) -> tuple[bytes, list[Write], str]:
        """A write from a client outside ``write_clients``: exception 01, nothing written."""
        why = f"{host} is not in write_clients: it may read, not write"
        self._repeats.log(log, "warning", "modbus_write_refused", key=host, peer=host, function=pdu[0])
        return bytes([pdu[0] | 0x80, ExceptionCode.ILLEGAL_FUNCTION]), [], why
