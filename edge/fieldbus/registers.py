"""The Modbus register map: ONE table, from which the server, the client mode, `edge registers`
and docs/register-map.md are all derived.

Addresses are 0-based (the number on the wire).  Outputs (the edge writes, the PLC reads) sit in
holding registers 0..43 so every PLC can read them with FC3; the PLC's inputs sit at 100..105.  The
status bits are mirrored as discrete inputs and the "bag arrived" trigger is also a coil, for PLCs
that prefer bit access.  Registers are only ever added at the end of a block: an address, once
published, never moves (`REGISTER_MAP_VERSION` counts the additions).

The code tables (status bits, result flags, command results) are here too; `edge.fieldbus.register_doc`
renders them with the enums they come from into `edge registers` and docs/register-map.md.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import edge
from edge.fieldbus.base import (
    DIMENSION_MAX_MM,
    ArrivalCounts,
    ArrivalRefusal,
    CommandOutcome,
    FieldbusValueError,
    Result,
    StationStatus,
)
from edge.packml import Command, CommandRefusal, State
from edge.results import DIMENSIONS, Evidence, ReasonCode

Table = Literal["holding", "input", "coil", "discrete"]
RegType = Literal["uint16", "int16", "uint32", "int32", "float32", "bool"]
Access = Literal["r", "rw"]
WordOrder = Literal["ABCD", "CDAB"]

#: Command-word value for "bag arrived", beside the PackTags CntrlCmd values 1..9.
TRIGGER_COMMAND = 100

#: Counts additions to the map (1: holding 0..26 and 100..103; 2: 27..39 and 104..105; 3: 40..43).
REGISTER_MAP_VERSION = 3


def package_version() -> tuple[int, int, int]:
    """The station software's version (``edge.__version__``) as major, minor, patch."""
    parts = [int("".join(ch for ch in p if ch.isdigit()) or 0) for p in edge.__version__.split(".")[:3]]
    major, minor, patch = [*parts, 0, 0, 0][:3]
    return major, minor, patch


class ExceptionCode(IntEnum):
    """The Modbus exception codes this server answers with."""

    ILLEGAL_FUNCTION = 0x01
    ILLEGAL_DATA_ADDRESS = 0x02
    ILLEGAL_DATA_VALUE = 0x03
    GATEWAY_TARGET_FAILED = 0x0B


class ModbusRefusal(Exception):
    """A request refused with a Modbus exception code (internal control flow, never escapes)."""

    def __init__(self, code: ExceptionCode, why: str) -> None:
        super().__init__(why)
        self.code = code
        self.why = why


@dataclass(frozen=True)
class Register:
    name: str
    table: Table
    address: int
    type: RegType
    scale: int
    unit: str
    access: Access
    description: str

    @property
    def width(self) -> int:
        """Number of 16-bit registers (or bits) the value occupies."""
        return 2 if self.type in ("uint32", "int32", "float32") else 1


class StatusBit:
    """Bit numbers in the ``status_bits`` register (and discrete-input addresses)."""

    READY = 0
    BUSY = 1
    RESULT_VALID = 2
    FAULT = 3
    INTERLOCKS_HEALTHY = 4
    RIG_HOMED = 5
    CLOCK_SYNCED = 6


#: (bit, discrete-input name, meaning) of each status bit: the one list the register, the discrete
#: inputs and the docs are made from.
STATUS_BITS: tuple[tuple[int, str, str], ...] = (
    (StatusBit.READY, "ready", "Execute, and no bag in the cycle or waiting: send the next bag"),
    (StatusBit.BUSY, "busy", "a bag's cycle runs"),
    (StatusBit.RESULT_VALID, "result_valid", "a result is shown and waits for its ack"),
    (StatusBit.FAULT, "fault", "a fault is latched (fault_code says which)"),
    (StatusBit.INTERLOCKS_HEALTHY, "interlocks_healthy", "e-stop chain, guard and motor all made"),
    (StatusBit.RIG_HOMED, "rig_homed", "the rig has its home reference"),
    (StatusBit.CLOCK_SYNCED, "clock_synced", "the wall clock is NTP-synchronised (timestamps hold)"),
)


class ResultFlag:
    """Bit numbers in the ``result_flags`` register."""

    CLOCK_UNSYNCED = 0
    CLOCK_SYNC_UNKNOWN = 1


RESULT_FLAGS: tuple[tuple[int, str, str], ...] = (
    (ResultFlag.CLOCK_UNSYNCED, "clock_unsynced", "result_time_s was stamped before the clock was synced"),
    (ResultFlag.CLOCK_SYNC_UNKNOWN, "clock_sync_unknown", "journalled by a release that did not record it"),
)

#: ``last_command_result`` values.
COMMAND_RESULTS: tuple[tuple[int, str], ...] = ((0, "none yet"), (1, "accepted"), (2, "refused"))


_STATE_LIST = ", ".join(f"{s.value} {s.name.title()}" for s in State)
_COMMAND_LIST = ", ".join(f"{c.value} {c.name.title()}" for c in Command)
_REASON_LIST = ", ".join(f"{r.value} {r.slug}" for r in ReasonCode)
_EVIDENCE_LIST = ", ".join(f"{e.value} {e.slug}" for e in Evidence)
_SIGMA_TEXT = "1-sigma uncertainty in 0.1 mm steps, 0 when not known"
_BITS_TEXT = ", ".join(f"bit{b} {n.replace('_', ' ')}" for b, n, _ in STATUS_BITS)
_FLAGS_TEXT = ", ".join(f"bit{b} {n}" for b, n, _ in RESULT_FLAGS)
_CMD_RESULT_TEXT = ", ".join(f"{v} {t}" for v, t in COMMAND_RESULTS)
_REFUSAL_LIST = ", ".join(f"{r.value} {r.name.lower()}" for r in CommandRefusal)
_ARRIVAL_REFUSAL_LIST = ", ".join(f"{r.value} {r.name.lower()}" for r in ArrivalRefusal)

REGISTERS: tuple[Register, ...] = (
    Register("heartbeat", "holding", 0, "uint16", 1, "", "r", "Counts up once a second, wraps 65535 → 0"),
    Register("packml_state", "holding", 1, "uint16", 1, "", "r", f"PackTags StateCurrent: {_STATE_LIST}"),
    Register("unit_mode", "holding", 2, "uint16", 1, "", "r", "1 Production, 2 Maintenance, 3 Manual"),
    Register("status_bits", "holding", 3, "uint16", 1, "", "r", _BITS_TEXT),
    Register("fault_code", "holding", 4, "uint16", 1, "", "r", "Latched fault, 0 = none (fault codes below)"),
    Register("sequence", "holding", 5, "uint16", 1, "", "r", "Result shown, 1..65535 (0 = none yet)"),
    Register("result_status", "holding", 6, "uint16", 1, "", "r", "0 none, 1 OK, 2 rejected, 3 failed"),
    Register("reason_code", "holding", 7, "uint16", 1, "", "r", f"Why not OK: {_REASON_LIST}"),
    Register("length_01mm", "holding", 8, "uint16", 10, "mm", "r", "Length in 0.1 mm steps"),
    Register("width_01mm", "holding", 9, "uint16", 10, "mm", "r", "Width in 0.1 mm steps"),
    Register("height_01mm", "holding", 10, "uint16", 10, "mm", "r", "Height in 0.1 mm steps"),
    Register("length_mm", "holding", 11, "float32", 1, "mm", "r", "Length"),
    Register("width_mm", "holding", 13, "float32", 1, "mm", "r", "Width"),
    Register("height_mm", "holding", 15, "float32", 1, "mm", "r", "Height"),
    Register(
        "volume_l", "holding", 17, "float32", 1, "L", "r", "Measured volume (height map), else L × W × H"
    ),
    Register("cycle_time_ms", "holding", 19, "uint32", 1, "ms", "r", "Arrival to result"),
    Register("length_sigma_01mm", "holding", 21, "uint16", 10, "mm", "r", f"Length {_SIGMA_TEXT}"),
    Register("width_sigma_01mm", "holding", 22, "uint16", 10, "mm", "r", f"Width {_SIGMA_TEXT}"),
    Register("height_sigma_01mm", "holding", 23, "uint16", 10, "mm", "r", f"Height {_SIGMA_TEXT}"),
    Register(
        "length_evidence", "holding", 24, "uint16", 1, "", "r", f"What the length rests on: {_EVIDENCE_LIST}"
    ),
    Register(
        "width_evidence", "holding", 25, "uint16", 1, "", "r", f"What the width rests on: {_EVIDENCE_LIST}"
    ),
    Register(
        "height_evidence", "holding", 26, "uint16", 1, "", "r", f"What the height rests on: {_EVIDENCE_LIST}"
    ),
    # Map version 2: appended, nothing above moved.
    Register(
        "tracking_id", "holding", 27, "uint32", 1, "", "r",
        "The PLC's tracking ID written with this bag's trigger (plc_tracking_id), 0 = none",
    ),
    Register("result_time_s", "holding", 29, "uint32", 1, "s", "r", "When the result became final (Unix)"),
    Register("result_flags", "holding", 31, "uint16", 1, "", "r", _FLAGS_TEXT),
    Register("command_count", "holding", 32, "uint16", 1, "", "r", "Counts commands judged, wraps 65535 → 0"),
    Register("last_command", "holding", 33, "uint16", 1, "", "r", "The newest command value judged"),
    Register("last_command_result", "holding", 34, "uint16", 1, "", "r", _CMD_RESULT_TEXT),
    Register("last_command_reason", "holding", 35, "uint16", 1, "", "r", f"Why refused: {_REFUSAL_LIST}"),
    Register("version_major", "holding", 36, "uint16", 1, "", "r", "Station software version: major"),
    Register("version_minor", "holding", 37, "uint16", 1, "", "r", "Station software version: minor"),
    Register("version_patch", "holding", 38, "uint16", 1, "", "r", "Station software version: patch"),
    Register(
        "register_map_version", "holding", 39, "uint16", 1, "", "r",
        f"This map's version ({REGISTER_MAP_VERSION})",
    ),
    # Map version 3: appended, nothing above moved.
    Register(
        "arrival_count", "holding", 40, "uint16", 1, "", "r",
        "Counts bag arrivals taken, each journalled before it counts; wraps 65535 → 0. "
        "Your trigger was taken when this counted up",
    ),
    Register(
        "arrivals_refused", "holding", 41, "uint16", 1, "", "r",
        "Counts arrivals refused (one bag at a time); wraps 65535 → 0",
    ),
    Register(
        "last_arrival_refusal", "holding", 42, "uint16", 1, "", "r", f"Why: {_ARRIVAL_REFUSAL_LIST}"
    ),
    Register(
        "photo_eye_chatter", "holding", 43, "uint16", 1, "", "r",
        "Counts photo-eye arrivals refused (the beam chattering on a bag); wraps 65535 → 0",
    ),
    Register(
        "command", "holding", 100, "uint16", 1, "", "rw",
        f"Write a command: {_COMMAND_LIST}, {TRIGGER_COMMAND} bag arrived. Reads back 0 once taken",
    ),
    Register("ack_sequence", "holding", 101, "uint16", 1, "", "rw", "Write the sequence you have consumed"),
    Register("plc_heartbeat", "holding", 102, "uint16", 1, "", "rw", "The PLC's own counter; write it often"),
    Register(
        "plc_conveyor_running", "holding", 103, "uint16", 1, "", "rw",
        "1 while the conveyor runs, 0 when it is stopped; write it with plc_heartbeat on every scan "
        "(FC16 102..103): the rig moves only while this reads 0 and was written recently",
    ),
    Register(
        "plc_tracking_id", "holding", 104, "uint32", 1, "", "rw",
        "Your ID for the next bag: write it before or with the trigger; taken with it, reads back 0",
    ),
    *(Register(n, "discrete", b, "bool", 1, "", "r", f"Mirror of status bit {b}") for b, n, _ in STATUS_BITS),
    Register("bag_arrived", "coil", 0, "bool", 1, "", "rw", "Write 1: bag is here. Reads back 0 once taken"),
)  # fmt: skip

BY_NAME: dict[str, Register] = {r.name: r for r in REGISTERS}

#: The contiguous output block (sequence and values) that client mode writes into the PLC.
RESULT_BLOCK_START = 0
RESULT_BLOCK_COUNT = 44
#: The PLC-writable block (command, ack, heartbeat, conveyor running, tracking ID).
COMMAND_BLOCK_START = 100
COMMAND_BLOCK_COUNT = 6


def _check_table() -> None:
    """The table's own invariants, checked at import so a bad edit fails every test at once."""
    seen: dict[tuple[str, int], str] = {}
    for r in REGISTERS:
        for a in range(r.address, r.address + r.width):
            key = (r.table, a)
            if key in seen:
                raise AssertionError(f"register {r.name} overlaps {seen[key]} at {r.table} {a}")
            seen[key] = r.name
        if (r.table in ("coil", "discrete")) != (r.type == "bool"):
            raise AssertionError(f"register {r.name}: bit tables hold bool, word tables hold words")
    out = [r for r in REGISTERS if r.table == "holding" and r.access == "r"]
    if min(r.address for r in out) != RESULT_BLOCK_START or (
        max(r.address + r.width for r in out) != RESULT_BLOCK_START + RESULT_BLOCK_COUNT
    ):
        raise AssertionError("result block bounds do not match the table")


_check_table()


# --- encoding ---------------------------------------------------------------------------------------


def words_from_32(value: int | float, reg_type: RegType, word_order: WordOrder) -> list[int]:
    """Two registers for a 32-bit value in the configured word order (bytes within a word: big endian)."""
    fmt = {"uint32": ">I", "int32": ">i", "float32": ">f"}[reg_type]
    try:
        raw = struct.pack(fmt, value)
    except struct.error as exc:
        raise FieldbusValueError(f"value {value!r} does not fit a {reg_type}") from exc
    hi, lo = struct.unpack(">HH", raw)
    return [hi, lo] if word_order == "ABCD" else [lo, hi]


def value_from_words(words: Sequence[int], reg_type: RegType, word_order: WordOrder) -> int | float:
    """Inverse of `words_from_32` (and identity for 16-bit types)."""
    if reg_type == "uint16":
        return words[0]
    if reg_type == "int16":
        return struct.unpack(">h", struct.pack(">H", words[0]))[0]
    hi, lo = (words[0], words[1]) if word_order == "ABCD" else (words[1], words[0])
    fmt = {"uint32": ">I", "int32": ">i", "float32": ">f"}[reg_type]
    return struct.unpack(fmt, struct.pack(">HH", hi, lo))[0]


def status_word(status: StationStatus, result_valid: bool, clock_synced: bool = False) -> int:
    bits = {
        StatusBit.READY: status.ready,
        StatusBit.BUSY: status.busy,
        StatusBit.RESULT_VALID: result_valid,
        StatusBit.FAULT: status.fault,
        StatusBit.INTERLOCKS_HEALTHY: status.interlocks_healthy,
        StatusBit.RIG_HOMED: status.rig_homed,
        StatusBit.CLOCK_SYNCED: clock_synced,
    }
    return sum(1 << bit for bit, on in bits.items() if on)


def result_flags(result: Result) -> int:
    """The ``result_flags`` word of a result."""
    if result.clock_synced is None:
        return 1 << ResultFlag.CLOCK_SYNC_UNKNOWN
    return 0 if result.clock_synced else 1 << ResultFlag.CLOCK_UNSYNCED


def command_values(outcome: CommandOutcome | None, count: int) -> dict[str, int]:
    """The command feedback registers for the newest verdict (``count``: commands judged so far)."""
    if outcome is None:
        return {"command_count": count, "last_command": 0, "last_command_result": 0, "last_command_reason": 0}
    return {
        "command_count": count & 0xFFFF,
        "last_command": outcome.command & 0xFFFF,
        "last_command_result": 1 if outcome.accepted else 2,
        "last_command_reason": int(outcome.refusal),
    }


def arrival_values(counts: ArrivalCounts) -> dict[str, int]:
    """The arrival gate's registers."""
    return {
        "arrival_count": counts.taken & 0xFFFF,
        "arrivals_refused": counts.refused & 0xFFFF,
        "last_arrival_refusal": int(counts.last_refusal),
        "photo_eye_chatter": counts.chatter & 0xFFFF,
    }


def identity_values() -> dict[str, int]:
    major, minor, patch = package_version()
    return {
        "version_major": major,
        "version_minor": minor,
        "version_patch": patch,
        "register_map_version": REGISTER_MAP_VERSION,
    }


def result_values(result: Result) -> dict[str, int | float]:
    """The engineering values of a result, keyed by register name (before scaling)."""
    return {
        "sequence": result.sequence,
        "result_status": result.status.code,
        "reason_code": int(result.reason),
        "length_01mm": result.length_mm,
        "width_01mm": result.width_mm,
        "height_01mm": result.height_mm,
        "length_mm": result.length_mm,
        "width_mm": result.width_mm,
        "height_mm": result.height_mm,
        "volume_l": result.volume_l,
        "cycle_time_ms": result.cycle_time_ms,
        **_quality_values(result),
        "tracking_id": result.tracking_id,
        "result_time_s": max(0, min(int(result.timestamp.timestamp()), 0xFFFFFFFF)),
        "result_flags": result_flags(result),
    }


def _quality_values(result: Result) -> dict[str, int | float]:
    """The sigma and evidence registers: the uncertainty clipped to what the register carries (a
    larger one is no more useful to a PLC), zeros (not known, ``none``) when the result has none."""
    if result.quality is None:
        return {f"{d}_{kind}": 0 for kind in ("sigma_01mm", "evidence") for d in DIMENSIONS}
    parts = list(result.quality)
    return {
        **{f"{d}_sigma_01mm": min(q.uncertainty_mm, DIMENSION_MAX_MM) for d, q in parts},
        **{f"{d}_evidence": int(q.evidence) for d, q in parts},
    }


def encode(reg: Register, value: int | float, word_order: WordOrder) -> list[int]:
    """Register words for an engineering value: scaled, rounded, range-checked."""
    if reg.type == "float32":
        return words_from_32(float(value), "float32", word_order)
    raw = round(value * reg.scale)
    if reg.type in ("uint32", "int32"):
        return words_from_32(raw, reg.type, word_order)
    lo, hi = (-32768, 32767) if reg.type == "int16" else (0, 65535)
    if not lo <= raw <= hi:
        raise FieldbusValueError(f"register {reg.name}: {value!r} × {reg.scale} does not fit a {reg.type}")
    return [raw & 0xFFFF]
