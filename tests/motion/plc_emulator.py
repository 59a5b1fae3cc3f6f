"""A small PLC axis program, as the plc-axis register block expects it, for tests.

`PlcAxisProgram.scan` is one PLC scan: it reads the edge's COMMAND/TARGET/SPEED registers and
returns the STATUS/ACTUAL/FAULT_CODE registers.  `ScriptedRegisters` runs it in virtual time behind
the `RegisterAccess` Protocol; the loopback test runs it beside a real pymodbus server.
"""

from __future__ import annotations

from collections.abc import Sequence

from edge.clock import Clock
from edge.motion.errors import DriveError
from edge.motion.plc_axis import ACTUAL, COMMAND, SPEED, STATUS, TARGET, Cmd, Sts, from_int16, to_int16


class PlcAxisProgram:
    """Moves at the requested speed (no ramps), homes to 0 in ``home_time_s``, can be told to fault."""

    def __init__(
        self, *, start_counts: int = 1234, ack_after_scans: int = 1, home_time_s: float = 0.5
    ) -> None:
        self.position = float(start_counts)
        self.homed = False
        self.moving = False
        self.homing_left_s = 0.0
        self.in_position = False
        self.ack = False
        self.ack_after_scans = ack_after_scans
        self.pending_scans = 0
        self.pending = Cmd.MOVE_REQUEST
        self.home_time_s = home_time_s
        self.target = 0
        self.speed = 0
        self.fault_code = 0
        self.never_ack = False
        self._last_cmd = Cmd(0)
        self.requests: list[tuple[str, int, int]] = []  # ("move", target, speed) / ("home", 0, speed)

    def scan(self, block: Sequence[int], dt_s: float) -> list[int]:
        cmd = Cmd(block[COMMAND] & 0x1F)
        rising = cmd & ~self._last_cmd
        self._last_cmd = cmd
        if Cmd.FAULT_RESET in rising:
            self.fault_code = 0
        enabled = Cmd.ENABLE in cmd and self.fault_code == 0
        if not enabled or Cmd.STOP in cmd:
            self.moving = False
            self.homing_left_s = 0.0
        if enabled and not self.never_ack and (Cmd.MOVE_REQUEST in rising or Cmd.HOME_REQUEST in rising):
            self.pending_scans = self.ack_after_scans
            self.pending = Cmd.MOVE_REQUEST if Cmd.MOVE_REQUEST in rising else Cmd.HOME_REQUEST
        if self.pending_scans > 0:
            self.pending_scans -= 1
            if self.pending_scans == 0:
                self.ack = True
                self.in_position = False
                self.speed = block[SPEED]
                if self.pending is Cmd.MOVE_REQUEST:
                    self.target = from_int16(block[TARGET])
                    self.moving = True
                    self.requests.append(("move", self.target, self.speed))
                else:
                    self.homing_left_s = self.home_time_s
                    self.moving = True
                    self.homed = False
                    self.requests.append(("home", 0, self.speed))
        if self.ack and not cmd & (Cmd.MOVE_REQUEST | Cmd.HOME_REQUEST):
            self.ack = False
        if self.moving and self.homing_left_s > 0:
            self.homing_left_s -= dt_s
            self.position -= self.speed * dt_s  # searching the switch towards the negative end
            if self.homing_left_s <= 0:
                self.position, self.homed, self.moving, self.in_position = 0.0, True, False, True
        elif self.moving:
            step = self.speed * dt_s
            remaining = self.target - self.position
            if abs(remaining) <= step:
                self.position, self.moving, self.in_position = float(self.target), False, True
            else:
                self.position += step if remaining > 0 else -step
        sts = Sts(0)
        for flag, on in (
            (Sts.IN_POSITION, self.in_position and not self.moving),
            (Sts.MOVING, self.moving),
            (Sts.FAULT, self.fault_code != 0),
            (Sts.HOMED, self.homed),
            (Sts.ENABLED, enabled),
            (Sts.ACK, self.ack),
        ):
            if on:
                sts |= flag
        return [int(sts), to_int16(round(self.position)), self.fault_code]


class ScriptedRegisters:
    """`RegisterAccess` in memory: every read runs one PLC scan for the virtual time since the last."""

    def __init__(self, program: PlcAxisProgram, clock: Clock, base: int = 100) -> None:
        self.program = program
        self.clock = clock
        self.base = base
        self.memory = [0] * 6
        self.writes: list[tuple[int, list[int]]] = []
        self.fail_reads_after: int | None = None
        self.reads = 0
        self.closed = False
        self._last_s = clock.now()

    async def read_holding(self, address: int, count: int) -> list[int]:
        self.reads += 1
        if self.fail_reads_after is not None and self.reads > self.fail_reads_after:
            raise DriveError("plc-axis 127.0.0.1:502: reading registers 103+3 failed: no response")
        now = self.clock.now()
        self.memory[STATUS : ACTUAL + 2] = self.program.scan(self.memory, now - self._last_s)
        self._last_s = now
        off = address - self.base
        return self.memory[off : off + count]

    async def write_holding(self, address: int, values: Sequence[int]) -> None:
        for v in values:
            assert 0 <= v <= 0xFFFF, v
        off = address - self.base
        self.memory[off : off + len(values)] = list(values)
        self.writes.append((address, list(values)))

    async def aclose(self) -> None:
        self.closed = True

    def commands(self) -> list[Cmd]:
        return [Cmd(v[0]) for a, v in self.writes if a == self.base + COMMAND]
