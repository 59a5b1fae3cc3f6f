"""Modbus client mode: the edge writes its results into the PLC's own holding registers.

The same meaning as server mode, moved onto configured PLC addresses: the result block (holding
0..39 of the register map, `RESULT_BLOCK_COUNT` registers) is written in one FC16 request at
``client.result_address`` so the PLC never sees half a result; the command block (command, ack,
PLC heartbeat, conveyor running, tracking ID) is read from ``client.command_address``.  A command
is taken by writing 0 back (a trigger's tracking ID too).  The
same `Handshake` holds a result until the PLC writes its sequence into the ack register.  A lost
PLC is retried with exponential back-off on an injected sleep.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import Protocol

from edge.fieldbus.base import EventSink, FieldbusError, Result, StationStatus
from edge.fieldbus.config import ModbusClientSection, ModbusSection
from edge.fieldbus.modbus_server import PlcLink
from edge.fieldbus.registers import (
    BY_NAME,
    COMMAND_BLOCK_COUNT,
    COMMAND_BLOCK_START,
    RESULT_BLOCK_COUNT,
    RESULT_BLOCK_START,
    TRIGGER_COMMAND,
    value_from_words,
)
from edge.log import RepeatLimiter, get_logger

log = get_logger("fieldbus.modbus_client")

Sleep = Callable[[float], Awaitable[None]]


class PlcConnection(Protocol):
    """The few Modbus operations client mode needs; errors come out as `FieldbusError`."""

    async def connect(self) -> None: ...

    async def read_words(self, address: int, count: int) -> list[int]: ...

    async def write_words(self, address: int, values: list[int]) -> None: ...

    def close(self) -> None: ...


class PymodbusConnection:
    """`PlcConnection` over pymodbus's async TCP client, with its own reconnect switched off (ours
    has the back-off and the logging)."""

    def __init__(self, cfg: ModbusClientSection) -> None:
        from pymodbus.client import AsyncModbusTcpClient

        self.cfg = cfg
        self._client = AsyncModbusTcpClient(
            cfg.plc_host, port=cfg.plc_port, timeout=cfg.timeout_s, retries=0, reconnect_delay=0
        )

    def _where(self) -> str:
        return f"PLC {self.cfg.plc_host}:{self.cfg.plc_port}"

    async def connect(self) -> None:
        from pymodbus.exceptions import ModbusException

        try:
            ok = await self._client.connect()
        except (ModbusException, OSError) as exc:
            raise FieldbusError(f"{self._where()}: cannot connect: {exc}") from exc
        if not ok:
            raise FieldbusError(f"{self._where()}: cannot connect")

    async def read_words(self, address: int, count: int) -> list[int]:
        from pymodbus.exceptions import ModbusException

        try:
            rr = await self._client.read_holding_registers(address, count=count, device_id=self.cfg.unit_id)
        except (ModbusException, OSError) as exc:
            raise FieldbusError(f"{self._where()}: reading holding {address}+{count} failed: {exc}") from exc
        if rr.isError():
            raise FieldbusError(
                f"{self._where()}: reading holding {address}+{count} refused with "
                f"exception {rr.exception_code}"
            )
        return list(rr.registers)

    async def write_words(self, address: int, values: list[int]) -> None:
        from pymodbus.exceptions import ModbusException

        try:
            rr = await self._client.write_registers(address, values, device_id=self.cfg.unit_id)
        except (ModbusException, OSError) as exc:
            raise FieldbusError(
                f"{self._where()}: writing holding {address}+{len(values)} failed: {exc}"
            ) from exc
        if rr.isError():
            raise FieldbusError(
                f"{self._where()}: writing holding {address}+{len(values)} refused with "
                f"exception {rr.exception_code}"
            )

    def close(self) -> None:
        self._client.close()


class ModbusClient:
    """A `FieldbusEndpoint` that pushes results into the PLC and polls its command block."""

    name = "modbus-client"

    def __init__(
        self,
        cfg: ModbusSection,
        *,
        connect: Callable[[ModbusClientSection], PlcConnection] = PymodbusConnection,
        sleep: Sleep = asyncio.sleep,
    ) -> None:
        self.cfg = cfg
        self.ccfg = cfg.client
        self._connect = connect
        self._sleep = sleep
        self.link = PlcLink(cfg, source="modbus-client")
        self.connected = False
        self.attempts = 0
        self._repeats = RepeatLimiter(every_s=10.0)
        self._task: asyncio.Task[None] | None = None
        self._heartbeat_task: asyncio.Task[None] | None = None
        self._last_ack: int | None = None

    def __repr__(self) -> str:
        state = "connected" if self.connected else "disconnected"
        return f"<ModbusClient {self.ccfg.plc_host}:{self.ccfg.plc_port} {state} {self.link.handshake!r}>"

    async def start(self, sink: EventSink) -> None:
        self.link.attach(sink)
        self._task = asyncio.create_task(self._run(), name="modbus client")
        self._heartbeat_task = asyncio.create_task(self._heartbeat(), name="modbus client heartbeat")

    async def show_result(self, result: Result) -> None:
        self.link.publish(result)

    async def show_status(self, status: StationStatus) -> None:
        self.link.set_status(status)

    def hold_acks(self) -> None:
        self.link.hold_acks = True

    async def ack_durable(self, sequence: int) -> None:
        self.link.ack_durable(sequence)

    async def aclose(self) -> None:
        for task in (self._task, self._heartbeat_task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        self._task = self._heartbeat_task = None

    async def _heartbeat(self) -> None:
        addr = BY_NAME["heartbeat"].address
        image = self.link.image
        while True:
            await self._sleep(self.cfg.heartbeat_period_s)
            image.holding[addr] = (image.holding[addr] + 1) & 0xFFFF

    async def _run(self) -> None:
        delay = self.ccfg.backoff_initial_s
        failing_since: str | None = None
        while True:
            conn = self._connect(self.ccfg)
            self.attempts += 1
            try:
                await conn.connect()
                self.connected = True
                if failing_since is not None:
                    log.info("plc_link_recovered", plc=self.ccfg.plc_host, after=failing_since)
                else:
                    log.info("plc_link_up", plc=self.ccfg.plc_host)
                failing_since = None
                delay = self.ccfg.backoff_initial_s
                await self._poll_forever(conn)
            except FieldbusError as exc:
                if failing_since is None:
                    log.warning("plc_link_down", error=str(exc), retry_in_s=delay)
                failing_since = failing_since or str(exc)
            finally:
                self.connected = False
                conn.close()
            await self._sleep(delay)
            delay = min(delay * 2, self.ccfg.backoff_max_s)

    async def poll_once(self, conn: PlcConnection) -> None:
        """One exchange: push the result block, read the command block, react."""
        image = self.link.image
        await conn.write_words(
            self.ccfg.result_address, image.output_block(RESULT_BLOCK_START, RESULT_BLOCK_COUNT)
        )
        command, ack, heartbeat, conveyor, *tracking = await conn.read_words(
            self.ccfg.command_address, COMMAND_BLOCK_COUNT
        )
        if command:
            # Take it (write 0) before acting, so a slow controller never sees it twice.
            cmd_addr = self.ccfg.command_address + BY_NAME["command"].address - COMMAND_BLOCK_START
            await conn.write_words(cmd_addr, [0])
            tracking_id = None
            if command == TRIGGER_COMMAND:
                tid_addr = cmd_addr + BY_NAME["plc_tracking_id"].address - BY_NAME["command"].address
                await conn.write_words(tid_addr, [0, 0])
                tracking_id = int(value_from_words(tracking, "uint32", self.cfg.word_order))
            self.link.command(command, tracking_id)
        if self._last_ack is not None and ack != self._last_ack:
            self.link.ack(ack)
        self._last_ack = ack
        self.link.peer_heartbeat(heartbeat)
        if conveyor in (0, 1):
            self.link.peer_signal("conveyor_running", conveyor)
        else:  # not refreshed: the value goes stale and the conveyor permissive drops
            # Every poll would say it again: the first, then once per 10 s with the count.
            self._repeats.log(log, "warning", "plc_conveyor_running_invalid", value=conveyor)

    async def _poll_forever(self, conn: PlcConnection) -> None:
        while True:
            await self.poll_once(conn)
            await self._sleep(self.ccfg.poll_interval_s)
