"""The PLC moves the rig: the edge writes a target and a request bit over Modbus and waits for in-position.

A common way to integrate with an existing drive: the PLC (or the drive's own controller) owns the
motion, its ramps and its homing; the edge only asks.  Each axis has a block of six holding
registers starting at its base address:

========  =============  =====================================================================
offset    written by     meaning
========  =============  =====================================================================
+0        edge           COMMAND bits: 0 MOVE_REQUEST, 1 HOME_REQUEST, 2 STOP, 3 ENABLE, 4 FAULT_RESET
+1        edge           TARGET, int16 two's complement, in counts (default 100 counts/deg = 0.01°)
+2        edge           SPEED, uint16, counts/s
+3        PLC            STATUS bits: 0 IN_POSITION, 1 MOVING, 2 FAULT, 3 HOMED, 4 ENABLED,
                         5 ACK (request latched), 6 LIMIT_MIN, 7 LIMIT_MAX
+4        PLC            ACTUAL position, int16 counts
+5        PLC            FAULT_CODE, the drive's own code (0 = none)
========  =============  =====================================================================

Handshake: the edge writes TARGET and SPEED, then sets MOVE_REQUEST; the PLC latches the request,
sets ACK and MOVING; the edge sees ACK and drops MOVE_REQUEST; the PLC drops ACK and, when done,
MOVING, and sets IN_POSITION.  Until ACK the edge counts the axis as moving, so a stale IN_POSITION
from the previous move is never mistaken for this one.  STOP is level: held until the next request.
ENABLE low means motor off; the PLC must also de-energise when the edge stops talking (its own
comms watchdog), because a dead edge cannot write ENABLE low.  Acceleration is the PLC's own.

The driver is written against the small `RegisterAccess` Protocol; `PymodbusRegisters` adapts
pymodbus's ``AsyncModbusTcpClient`` to it and turns its errors into `DriveError`.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import IntFlag
from typing import TYPE_CHECKING, Any

from edge.clock import Clock
from edge.errors import ConfigError
from edge.log import get_logger
from edge.motion.config import PlcAxisSection
from edge.motion.driver import DriveStatus, RegisterAccess
from edge.motion.errors import DriveError

if TYPE_CHECKING:
    from edge.motion.config import MotionSection
    from edge.motion.driver import AxisDriver
    from edge.motion.registry import DriverParts

log = get_logger("motion.plc_axis")

COMMAND, TARGET, SPEED, STATUS, ACTUAL, FAULT_CODE = range(6)
BLOCK_SIZE = 6
FAULT_RESET_TIMEOUT_S = 1.0


class Cmd(IntFlag):
    MOVE_REQUEST = 1 << 0
    HOME_REQUEST = 1 << 1
    STOP = 1 << 2
    ENABLE = 1 << 3
    FAULT_RESET = 1 << 4


class Sts(IntFlag):
    IN_POSITION = 1 << 0
    MOVING = 1 << 1
    FAULT = 1 << 2
    HOMED = 1 << 3
    ENABLED = 1 << 4
    ACK = 1 << 5
    LIMIT_MIN = 1 << 6
    LIMIT_MAX = 1 << 7


def to_int16(value: int) -> int:
    """A signed value as a 16-bit register (two's complement)."""
    if not -32768 <= value <= 32767:
        raise ValueError(f"{value} does not fit a signed 16-bit register")
    return value & 0xFFFF


def from_int16(register: int) -> int:
    """A 16-bit register as a signed value."""
    return register - 0x10000 if register & 0x8000 else register


class PlcAxisDriver:
    """One axis moved by the PLC (see the module docstring for the register block)."""

    native_homing = True

    def __init__(
        self,
        name: str,
        registers: RegisterAccess,
        *,
        clock: Clock,
        base_register: int,
        counts_per_unit: int,
        span: tuple[float, float],
        owns: bool,
    ) -> None:
        if not 0 <= base_register <= 65535 - BLOCK_SIZE:
            raise ConfigError(f"plc-axis {name}: base register {base_register} leaves no room for its block")
        for end in span:
            if not -32768 <= round(end * counts_per_unit) <= 32767:
                raise ConfigError(
                    f"plc-axis {name}: soft limit {end:g} at {counts_per_unit} counts per unit does not fit "
                    f"a signed 16-bit register (±32767 counts)"
                )
        self.name = name
        self._regs = registers
        self._clock = clock
        self._base = base_register
        self._counts = counts_per_unit
        self._owns = owns
        self._command = Cmd(0)
        self._awaiting_ack = False

    # -- AxisDriver -----------------------------------------------------------------------------

    async def enable(self) -> None:
        await self._write_command((self._command | Cmd.ENABLE) & ~Cmd.STOP)

    async def disable(self) -> None:
        self._awaiting_ack = False
        await self._write_command(Cmd.STOP)

    async def begin_move(self, target: float, speed: float, accel: float) -> None:
        await self._regs.write_holding(self._base + TARGET, [self._encode(target), self._speed_counts(speed)])
        self._awaiting_ack = True
        await self._write_command((self._command | Cmd.MOVE_REQUEST) & ~(Cmd.HOME_REQUEST | Cmd.STOP))

    async def begin_home(self, speed: float) -> None:
        await self._regs.write_holding(self._base + SPEED, [self._speed_counts(speed)])
        self._awaiting_ack = True
        await self._write_command((self._command | Cmd.HOME_REQUEST) & ~(Cmd.MOVE_REQUEST | Cmd.STOP))

    async def halt(self) -> None:
        self._awaiting_ack = False
        await self._write_command((self._command & Cmd.ENABLE) | Cmd.STOP)

    async def set_position(self, position: float) -> None:
        raise DriveError(f"plc-axis {self.name}: the PLC owns the position reference; it homes itself")

    async def clear_fault(self) -> None:
        # FAULT_RESET is held until the PLC shows the fault gone: a pulse shorter than its scan is lost
        await self._write_command(self._command | Cmd.FAULT_RESET)
        try:
            deadline = self._clock.now() + FAULT_RESET_TIMEOUT_S
            while True:
                status_reg = (await self._regs.read_holding(self._base + STATUS, 1))[0]
                if not status_reg & Sts.FAULT:
                    return
                if self._clock.now() > deadline:
                    raise DriveError(
                        f"plc-axis {self.name}: the PLC still reports a fault {FAULT_RESET_TIMEOUT_S:g} s "
                        "after FAULT_RESET"
                    )
                await self._clock.sleep(0.01)
        finally:
            await self._write_command(self._command & ~Cmd.FAULT_RESET)

    async def read_status(self) -> DriveStatus:
        status_reg, actual, fault_code = await self._regs.read_holding(self._base + STATUS, 3)
        sts = Sts(status_reg & 0xFF)
        if self._awaiting_ack and Sts.ACK in sts:
            self._awaiting_ack = False
            await self._write_command(self._command & ~(Cmd.MOVE_REQUEST | Cmd.HOME_REQUEST))
        fault = None
        if Sts.FAULT in sts:
            fault = f"PLC reports drive fault code {fault_code} on {self.name}"
        return DriveStatus(
            position=from_int16(actual) / self._counts,
            moving=self._awaiting_ack or Sts.MOVING in sts,
            homed=Sts.HOMED in sts,
            home_switch=None,
            limit_switch=bool(sts & (Sts.LIMIT_MIN | Sts.LIMIT_MAX)),
            fault=fault,
        )

    async def aclose(self) -> None:
        try:
            await self.disable()
        except DriveError as exc:  # the PLC's comms watchdog must then take the motor off
            log.error("disable_failed_on_close", axis=self.name, error=str(exc))
        finally:
            if self._owns:
                await self._regs.aclose()

    def __repr__(self) -> str:
        return f"PlcAxisDriver({self.name!r}, base={self._base}, command={self._command!r})"

    # -- encoding -------------------------------------------------------------------------------

    def _encode(self, position: float) -> int:
        counts = round(position * self._counts)
        try:
            return to_int16(counts)
        except ValueError:
            raise DriveError(
                f"plc-axis {self.name}: target {position:g} is {counts} counts, "
                "outside a signed 16-bit register"
            ) from None

    def _speed_counts(self, speed: float) -> int:
        counts = round(speed * self._counts)
        if not 0 < counts <= 0xFFFF:
            raise DriveError(f"plc-axis {self.name}: speed {speed:g} is {counts} counts/s, outside 1..65535")
        return counts

    async def _write_command(self, command: Cmd) -> None:
        await self._regs.write_holding(self._base + COMMAND, [int(command)])
        self._command = command


class PymodbusRegisters:
    """`RegisterAccess` over pymodbus's ``AsyncModbusTcpClient``; its errors become `DriveError`."""

    def __init__(self, client: Any, *, device_id: int, where: str) -> None:
        self._client = client
        self._device_id = device_id
        self._where = where

    async def read_holding(self, address: int, count: int) -> list[int]:
        from pymodbus.exceptions import ModbusException

        try:
            rr = await self._client.read_holding_registers(address, count=count, device_id=self._device_id)
        except ModbusException as exc:
            raise DriveError(
                f"plc-axis {self._where}: reading registers {address}+{count} failed: {exc}"
            ) from exc
        if rr.isError():
            raise DriveError(f"plc-axis {self._where}: reading registers {address}+{count} answered {rr}")
        return list(rr.registers)

    async def write_holding(self, address: int, values: Sequence[int]) -> None:
        from pymodbus.exceptions import ModbusException

        try:
            rr = await self._client.write_registers(address, list(values), device_id=self._device_id)
        except ModbusException as exc:
            raise DriveError(f"plc-axis {self._where}: writing registers at {address} failed: {exc}") from exc
        if rr.isError():
            raise DriveError(f"plc-axis {self._where}: writing registers at {address} answered {rr}")

    async def aclose(self) -> None:
        self._client.close()


async def open_modbus_registers(cfg: PlcAxisSection) -> PymodbusRegisters:
    """Connect to the PLC; `DriveError` if it cannot be reached."""
    from pymodbus.client import AsyncModbusTcpClient

    where = f"{cfg.host}:{cfg.port}"
    client = AsyncModbusTcpClient(
        cfg.host, port=cfg.port, timeout=cfg.timeout_s, retries=1, reconnect_delay=0.5
    )
    if not await client.connect():
        client.close()
        raise DriveError(f"plc-axis: cannot connect to the PLC at {where}")
    log.info("plc_connected", where=where, device_id=cfg.device_id)
    return PymodbusRegisters(client, device_id=cfg.device_id, where=where)


async def open_plc_axis(cfg: MotionSection, parts: DriverParts) -> tuple[AxisDriver, AxisDriver | None]:
    """The ``plc-axis`` entry of the axis-driver registry: rail and (when enabled) lift blocks on one
    register connection, the injected one or a Modbus TCP client opened here (and closed with the rail)."""
    p, clock = cfg.plc_axis, parts.clock
    owns = parts.registers is None
    regs: RegisterAccess = await open_modbus_registers(p) if parts.registers is None else parts.registers
    try:
        rail = PlcAxisDriver(
            "rail",
            regs,
            clock=clock,
            base_register=p.rail_base_register,
            counts_per_unit=p.rail_counts_per_deg,
            span=(cfg.rail.soft_min_deg, cfg.rail.soft_max_deg),
            owns=owns,
        )
        if not cfg.lift.enabled:
            return rail, None
        lift = PlcAxisDriver(
            "lift",
            regs,
            clock=clock,
            base_register=p.lift_base_register,
            counts_per_unit=p.lift_counts_per_mm,
            span=(cfg.lift.soft_min_mm, cfg.lift.soft_max_mm),
            owns=False,
        )
    except ConfigError:
        if owns:
            await regs.aclose()
        raise
    return rail, lift
