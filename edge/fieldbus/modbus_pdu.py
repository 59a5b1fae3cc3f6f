"""Modbus application protocol, pure: MBAP framing and request handling over a `RegisterImage`.

No sockets here: the server shell reads bytes, this module decides what they mean.  A request that is
well framed but asks for something wrong gets a Modbus exception response; a frame that cannot be
parsed raises `MalformedFrame` and the shell drops that connection.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

from edge.errors import EdgeError
from edge.fieldbus.base import CommandOutcome, Result, StationStatus
from edge.fieldbus.device_id import read_device_identification
from edge.fieldbus.registers import (
    BY_NAME,
    REGISTERS,
    STATUS_BITS,
    TRIGGER_COMMAND,
    ExceptionCode,
    ModbusRefusal,
    Register,
    WordOrder,
    arrival_values,
    command_values,
    encode,
    identity_values,
    result_values,
    status_word,
)
from edge.packml import Command

MBAP_HEADER_LEN = 7
MAX_PDU_LEN = 253
VALID_COMMANDS = frozenset({0, TRIGGER_COMMAND, *(int(c) for c in Command)})


class MalformedFrame(EdgeError, ValueError):
    """Bytes that are not a Modbus TCP frame; the connection that sent them is closed."""


@dataclass(frozen=True)
class Mbap:
    transaction_id: int
    protocol_id: int
    length: int  # bytes after the length field: unit id + PDU
    unit_id: int

    @property
    def pdu_len(self) -> int:
        return self.length - 1


def parse_mbap(header: bytes) -> Mbap:
    """Parse the 7-byte MBAP header; refuse a protocol id other than 0 or an impossible length."""
    if len(header) != MBAP_HEADER_LEN:
        raise MalformedFrame(f"MBAP header is {len(header)} bytes, expected {MBAP_HEADER_LEN}")
    tid, pid, length, uid = struct.unpack(">HHHB", header)
    if pid != 0:
        raise MalformedFrame(f"MBAP protocol id is {pid}, Modbus uses 0")
    if not 2 <= length <= MAX_PDU_LEN + 1:
        raise MalformedFrame(f"MBAP length {length} is outside 2..{MAX_PDU_LEN + 1}")
    return Mbap(tid, pid, length, uid)


def frame(mbap: Mbap, pdu: bytes) -> bytes:
    """A response frame echoing the request's transaction and unit id."""
    return struct.pack(">HHHB", mbap.transaction_id, 0, len(pdu) + 1, mbap.unit_id) + pdu


@dataclass(frozen=True)
class Write:
    """One register the peer wrote (after every check passed)."""

    register: Register
    value: int


class RegisterImage:
    """The values the PLC reads, built from the register table, with the write rules it enforces."""

    def __init__(self, word_order: WordOrder = "ABCD") -> None:
        self.word_order: WordOrder = word_order
        self.holding: dict[int, int] = {}
        self.bits: dict[str, dict[int, bool]] = {"coil": {}, "discrete": {}}
        self._owner: dict[tuple[str, int], Register] = {}
        self.refused_command: int | None = None  # the last command value refused (for its feedback)
        for r in REGISTERS:
            for a in range(r.address, r.address + r.width):
                self._owner[(r.table, a)] = r
                if r.table == "holding":
                    self.holding[a] = 0
                elif r.table in self.bits:
                    self.bits[r.table][a] = False
        for name, value in identity_values().items():
            self.set(name, value)

    def set(self, name: str, value: int | float) -> None:
        reg = BY_NAME[name]
        for i, w in enumerate(encode(reg, value, self.word_order)):
            self.holding[reg.address + i] = w

    def get(self, name: str) -> int:
        return self.holding[BY_NAME[name].address]

    def show_result(self, result: Result) -> None:
        for name, value in result_values(result).items():
            self.set(name, value)

    def show_status(self, status: StationStatus, result_valid: bool, clock_synced: bool = False) -> None:
        self.set("packml_state", int(status.state))
        self.set("unit_mode", int(status.unit_mode))
        self.set("fault_code", status.fault_code)
        for name, value in arrival_values(status.arrivals).items():
            self.set(name, value)
        word = status_word(status, result_valid, clock_synced)
        self.set("status_bits", word)
        for bit, name, _ in STATUS_BITS:
            self.bits["discrete"][BY_NAME[name].address] = bool(word >> bit & 1)

    def show_command(self, outcome: CommandOutcome, count: int) -> None:
        """The command feedback registers: ``outcome`` is the ``count``-th command judged."""
        for name, value in command_values(outcome, count).items():
            self.set(name, value)

    def output_block(self, start: int, count: int) -> list[int]:
        return [self.holding[a] for a in range(start, start + count)]

    # --- access rules ----------------------------------------------------------------------------

    def read_words(self, table: str, address: int, count: int) -> list[int]:
        if table != "holding":
            raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_ADDRESS, f"no {table} registers in the map")
        missing = [a for a in range(address, address + count) if a not in self.holding]
        if missing:
            raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_ADDRESS, f"holding {missing[0]} is not in the map")
        return [self.holding[a] for a in range(address, address + count)]

    def read_bits(self, table: str, address: int, count: int) -> list[bool]:
        store = self.bits[table]
        missing = [a for a in range(address, address + count) if a not in store]
        if missing:
            raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_ADDRESS, f"{table} {missing[0]} is not in the map")
        return [store[a] for a in range(address, address + count)]

    def _writable(self, table: str, address: int, count: int) -> list[Register]:
        regs: list[Register] = []
        for a in range(address, address + count):
            reg = self._owner.get((table, a))
            if reg is None:
                raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_ADDRESS, f"{table} {a} is not in the map")
            if reg.access != "rw":
                raise ModbusRefusal(
                    ExceptionCode.ILLEGAL_DATA_ADDRESS, f"{reg.name} ({table} {a}) is read-only"
                )
            regs.append(reg)
        return regs

    def write_words(self, address: int, values: Sequence[int]) -> list[Write]:
        """Check every register first, then write all of them: a refused request changes nothing."""
        regs = self._writable("holding", address, len(values))
        for reg, v in zip(regs, values, strict=True):
            if reg.name == "command" and v not in VALID_COMMANDS:
                self.refused_command = v
                raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_VALUE, f"command {v} is not a known command")
            if reg.name == "plc_conveyor_running" and v not in (0, 1):
                raise ModbusRefusal(
                    ExceptionCode.ILLEGAL_DATA_VALUE,
                    f"plc_conveyor_running {v} is not 0 (stopped) or 1 (running)",
                )
        for a, v in enumerate(values, start=address):
            self.holding[a] = v
        return [Write(reg, v) for reg, v in zip(regs, values, strict=True)]

    def write_bits(self, address: int, values: Sequence[bool]) -> list[Write]:
        regs = self._writable("coil", address, len(values))
        for a, v in enumerate(values, start=address):
            self.bits["coil"][a] = v
        return [Write(reg, int(v)) for reg, v in zip(regs, values, strict=True)]


# --- request handling -------------------------------------------------------------------------------


def _need(pdu: bytes, n: int, what: str) -> None:
    if len(pdu) < n:
        raise MalformedFrame(f"{what} PDU is {len(pdu)} bytes, needs at least {n}")


def _exact(pdu: bytes, n: int, what: str) -> None:
    if len(pdu) != n:
        raise MalformedFrame(f"{what} PDU is {len(pdu)} bytes, expected {n}")


def _pack_bits(bits: Sequence[bool]) -> bytes:
    out = bytearray((len(bits) + 7) // 8)
    for i, b in enumerate(bits):
        if b:
            out[i // 8] |= 1 << (i % 8)
    return bytes(out)


def _unpack_bits(data: bytes, count: int) -> list[bool]:
    return [bool(data[i // 8] >> (i % 8) & 1) for i in range(count)]


def _check_qty(qty: int, lo: int, hi: int) -> None:
    if not lo <= qty <= hi:
        raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_VALUE, f"quantity {qty} is outside {lo}..{hi}")


def refuse_unit(pdu: bytes, unit_id: int) -> tuple[bytes, list[Write], str]:
    """The answer to a request for a unit ID this server is not: exception 0B, as a gateway answers
    for a device that is not behind it; nothing is read or written."""
    if not pdu:
        raise MalformedFrame("empty PDU")
    fc = pdu[0] & 0x7F
    why = f"unit ID {unit_id} is not served here"
    return bytes([fc | 0x80, ExceptionCode.GATEWAY_TARGET_FAILED]), [], why


def handle_pdu(pdu: bytes, image: RegisterImage) -> tuple[bytes, list[Write], str | None]:
    """Answer one request PDU: (response PDU, writes made, refusal reason or None)."""
    if not pdu:
        raise MalformedFrame("empty PDU")
    fc = pdu[0]
    try:
        if fc == 0x2B:
            return read_device_identification(pdu), [], None
        response, writes = _dispatch(fc, pdu, image)
    except ModbusRefusal as refusal:
        return bytes([fc | 0x80, refusal.code]), [], refusal.why
    return response, writes, None


def _dispatch(fc: int, pdu: bytes, image: RegisterImage) -> tuple[bytes, list[Write]]:
    if fc in (0x01, 0x02):
        _exact(pdu, 5, f"FC{fc}")
        address, qty = struct.unpack(">HH", pdu[1:5])
        _check_qty(qty, 1, 2000)
        bits = image.read_bits("coil" if fc == 0x01 else "discrete", address, qty)
        data = _pack_bits(bits)
        return bytes([fc, len(data)]) + data, []
    if fc in (0x03, 0x04):
        _exact(pdu, 5, f"FC{fc}")
        address, qty = struct.unpack(">HH", pdu[1:5])
        _check_qty(qty, 1, 125)
        words = image.read_words("holding" if fc == 0x03 else "input", address, qty)
        return bytes([fc, 2 * qty]) + struct.pack(f">{qty}H", *words), []
    if fc == 0x05:
        _exact(pdu, 5, "FC5")
        address, raw = struct.unpack(">HH", pdu[1:5])
        if raw not in (0x0000, 0xFF00):
            raise ModbusRefusal(
                ExceptionCode.ILLEGAL_DATA_VALUE, f"coil value 0x{raw:04X} is not 0x0000/0xFF00"
            )
        return pdu, image.write_bits(address, [raw == 0xFF00])
    if fc == 0x06:
        _exact(pdu, 5, "FC6")
        address, value = struct.unpack(">HH", pdu[1:5])
        return pdu, image.write_words(address, [value])
    if fc == 0x0F:
        _need(pdu, 6, "FC15")
        address, qty, nbytes = struct.unpack(">HHB", pdu[1:6])
        _exact(pdu, 6 + nbytes, "FC15")
        _check_qty(qty, 1, 1968)
        if nbytes != (qty + 7) // 8:
            raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_VALUE, f"byte count {nbytes} ≠ {(qty + 7) // 8}")
        writes = image.write_bits(address, _unpack_bits(pdu[6:], qty))
        return pdu[:5], writes
    if fc == 0x10:
        _need(pdu, 6, "FC16")
        address, qty, nbytes = struct.unpack(">HHB", pdu[1:6])
        _exact(pdu, 6 + nbytes, "FC16")
        _check_qty(qty, 1, 123)
        if nbytes != 2 * qty:
            raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_VALUE, f"byte count {nbytes} ≠ {2 * qty}")
        values = list(struct.unpack(f">{qty}H", pdu[6:]))
        return pdu[:5], image.write_words(address, values)
    if fc == 0x17:
        _need(pdu, 10, "FC23")
        r_addr, r_qty, w_addr, w_qty, nbytes = struct.unpack(">HHHHB", pdu[1:10])
        _exact(pdu, 10 + nbytes, "FC23")
        _check_qty(r_qty, 1, 125)
        _check_qty(w_qty, 1, 121)
        if nbytes != 2 * w_qty:
            raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_VALUE, f"byte count {nbytes} ≠ {2 * w_qty}")
        # Check the read range before writing so a refused request changes nothing.
        image.read_words("holding", r_addr, r_qty)
        writes = image.write_words(w_addr, list(struct.unpack(f">{w_qty}H", pdu[10:])))
        words = image.read_words("holding", r_addr, r_qty)
        return bytes([fc, 2 * r_qty]) + struct.pack(f">{r_qty}H", *words), writes
    raise ModbusRefusal(ExceptionCode.ILLEGAL_FUNCTION, f"function code {fc} is not supported")
