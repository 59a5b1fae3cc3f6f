"""The Modbus register map: ONE table, from which the server, the client mode, `edge registers`
and docs/register-map.md are all derived.

Addresses are 0-based (the number on the wire).  Outputs (the edge writes, the PLC reads) sit in
holding registers 0..26 so every PLC can read them with FC3; the PLC's inputs sit at 100..103.  The
status bits are mirrored as discrete inputs and the "bag arrived" trigger is also a coil, for PLCs
that prefer bit access.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from edge.faults import FaultCode
from edge.fieldbus.base import DIMENSION_MAX_MM, FieldbusValueError, Result, StationStatus
from edge.packml import Command, State
from edge.results import DIMENSIONS, Evidence, ReasonCode

Table = Literal["holding", "input", "coil", "discrete"]
RegType = Literal["uint16", "int16", "uint32", "int32", "float32", "bool"]
Access = Literal["r", "rw"]
WordOrder = Literal["ABCD", "CDAB"]

#: Command-word value for "bag arrived", beside the PackTags CntrlCmd values 1..9.
TRIGGER_COMMAND = 100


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


_STATE_LIST = ", ".join(f"{s.value} {s.name.title()}" for s in State)
_COMMAND_LIST = ", ".join(f"{c.value} {c.name.title()}" for c in Command)
_REASON_LIST = ", ".join(f"{r.value} {r.slug}" for r in ReasonCode)
_FAULT_LIST = ", ".join(f"{int(c)} {c.name.lower()}" for c in FaultCode)
_EVIDENCE_LIST = ", ".join(f"{e.value} {e.slug}" for e in Evidence)
_SIGMA_TEXT = "1-sigma uncertainty in 0.1 mm steps, 0 when not known"

REGISTERS: tuple[Register, ...] = (
    Register("heartbeat", "holding", 0, "uint16", 1, "", "r", "Counts up once a second, wraps 65535 → 0"),
    Register("packml_state", "holding", 1, "uint16", 1, "", "r", f"PackTags StateCurrent: {_STATE_LIST}"),
    Register("unit_mode", "holding", 2, "uint16", 1, "", "r", "1 Production, 2 Maintenance, 3 Manual"),
    Register(
        "status_bits", "holding", 3, "uint16", 1, "", "r",
        "bit0 ready, bit1 busy, bit2 result valid, bit3 fault, bit4 interlocks healthy, bit5 rig homed",
    ),
    Register("fault_code", "holding", 4, "uint16", 1, "", "r", f"Latched fault: {_FAULT_LIST}"),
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
    Register("ready", "discrete", 0, "bool", 1, "", "r", "Mirror of status bit 0"),
    Register("busy", "discrete", 1, "bool", 1, "", "r", "Mirror of status bit 1"),
    Register("result_valid", "discrete", 2, "bool", 1, "", "r", "Mirror of status bit 2"),
    Register("fault", "discrete", 3, "bool", 1, "", "r", "Mirror of status bit 3"),
    Register("interlocks_healthy", "discrete", 4, "bool", 1, "", "r", "Mirror of status bit 4"),
    Register("rig_homed", "discrete", 5, "bool", 1, "", "r", "Mirror of status bit 5"),
    Register("bag_arrived", "coil", 0, "bool", 1, "", "rw", "Write 1: bag is here. Reads back 0 once taken"),
)  # fmt: skip

BY_NAME: dict[str, Register] = {r.name: r for r in REGISTERS}

#: The contiguous output block (sequence and values) that client mode writes into the PLC.
RESULT_BLOCK_START = 0
RESULT_BLOCK_COUNT = 27
#: The PLC-writable block (command, ack, heartbeat, conveyor running).
COMMAND_BLOCK_START = 100
COMMAND_BLOCK_COUNT = 4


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


def status_word(status: StationStatus, result_valid: bool) -> int:
    bits = {
        StatusBit.READY: status.ready,
        StatusBit.BUSY: status.busy,
        StatusBit.RESULT_VALID: result_valid,
        StatusBit.FAULT: status.fault,
        StatusBit.INTERLOCKS_HEALTHY: status.interlocks_healthy,
        StatusBit.RIG_HOMED: status.rig_homed,
    }
    return sum(1 << bit for bit, on in bits.items() if on)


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


# --- documentation ----------------------------------------------------------------------------------


def as_json_rows(word_order: WordOrder = "ABCD") -> list[dict[str, object]]:
    """The map as the JSON rows of `edge registers --json`."""
    rows: list[dict[str, object]] = []
    for r in REGISTERS:
        rows.append(
            {
                "name": r.name,
                "table": r.table,
                "address": r.address,
                "type": "uint16" if r.type == "bool" else r.type,
                "scale": r.scale,
                "unit": r.unit,
                "access": r.access,
                "word_order": word_order if r.width == 2 else None,
                "description": r.description,
            }
        )
    return rows


def render_json(word_order: WordOrder = "ABCD") -> str:
    return json.dumps(as_json_rows(word_order), indent=2, ensure_ascii=False) + "\n"


def render_markdown(word_order: WordOrder = "ABCD") -> str:
    """The map as one Markdown table."""
    lines = [
        "| Name | Table | Address | Type | Scale | Unit | Access | Word order | Description |",
        "|---|---|---:|---|---:|---|---|---|---|",
    ]
    for row, r in zip(as_json_rows(word_order), REGISTERS, strict=True):
        addr = f"{r.address}" if r.width == 1 else f"{r.address}–{r.address + 1}"
        typ = "bit" if r.type == "bool" else r.type
        lines.append(
            f"| `{r.name}` | {r.table} | {addr} | {typ} | {r.scale} | {r.unit} | {r.access} | "
            f"{row['word_order'] or ''} | {r.description} |"
        )
    return "\n".join(lines) + "\n"


_BLOCK_LAST = RESULT_BLOCK_START + RESULT_BLOCK_COUNT - 1
_QUALITY_AT = BY_NAME["length_sigma_01mm"].address  # sigmas then evidence codes, to the block's end

HANDSHAKE_DIAGRAM = f"""\
```
                result 7            result 8             PLC acks 7:           PLC acks 8:
                published           published            8 shown now           none waiting
                                    (queued)
                    |                   |                     |                     |
sequence     ..6....|77777777777777777777777777777777777777777|888888888888888888888|88888888888
values       ..old..|values of 7..............................|values of 8..........|values of 8 stay
result_valid _______|‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾|‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾‾|___________
ack_sequence ................................................7.....................8...........
```

1. The edge changes values, `sequence` and `result_valid` (status bit 2) together, between two
   requests, so no read sees half a result.
2. The PLC sees `result_valid` = 1, reads the values, and writes `sequence` into `ack_sequence`.
3. Only an ack equal to the shown `sequence` counts; any other value is ignored and changes nothing.
4. A result published while another is unacknowledged waits in order (result 8 above): nothing on
   the wire changes until the ack.  On the ack the next queued result is shown at once (valid stays
   1 with a new sequence), or `result_valid` clears when none is waiting; the last values stay.
5. Read `sequence` and the values in one request (FC3, {RESULT_BLOCK_START}..{_BLOCK_LAST}).
"""


MBPOLL_SNIPPET = f"""\
```sh
# Holding registers {RESULT_BLOCK_START}..{_BLOCK_LAST}, 0-based addresses (-0), unit 1, poll once (-1):
mbpoll -m tcp -a 1 -t 4 -0 -r {RESULT_BLOCK_START} -c {RESULT_BLOCK_COUNT} -1 -p 502 127.0.0.1
# L, W, H and volume as float32 (ABCD = big-endian word order, -B), registers 11..18:
mbpoll -m tcp -a 1 -t 4:float -B -0 -r 11 -c 4 -1 -p 502 127.0.0.1
# 1-sigma uncertainty of L, W, H (0.1 mm), then their evidence codes, registers {_QUALITY_AT}..{_BLOCK_LAST}:
mbpoll -m tcp -a 1 -t 4 -0 -r {_QUALITY_AT} -c {_BLOCK_LAST - _QUALITY_AT + 1} -1 -p 502 127.0.0.1
# Acknowledge sequence 7 (write holding register 101), then send Start (2) to the command word (100):
mbpoll -m tcp -a 1 -t 4 -0 -r 101 -p 502 127.0.0.1 7
mbpoll -m tcp -a 1 -t 4 -0 -r 100 -p 502 127.0.0.1 2
```

For a CDAB-configured station drop `-B`.  The station listens on 127.0.0.1 unless `[modbus] bind_host`
says otherwise, and only clients in `allow_clients` get an answer.
"""


def render_doc() -> str:
    """docs/register-map.md, generated: `edge registers --doc > docs/register-map.md`."""
    return (
        "# Modbus register map\n\n"
        "<!-- Generated from edge/fieldbus/registers.py by `edge registers --doc`; "
        "do not edit by hand. -->\n\n"
        "Addresses are 0-based (the number on the wire; add 1 for 1-based tools, 40001 for the classic "
        "holding-register notation).  32-bit values use ABCD word order unless `[modbus] word_order = "
        '"CDAB"` is configured; bytes within a word are always big-endian.  A value stored with scale *s* '
        "holds *value × s* (so 12345 in `length_01mm` is 1234.5 mm).\n\n"
        + render_markdown()
        + "\n## Exceptions\n\n"
        "- Writing a read-only register (or an address not in the map): exception 02, illegal data address; "
        "nothing changes.\n"
        "- A `command` value that is not in the list, or a coil value other than 0/1: exception 03, "
        "illegal data value.\n"
        "- Function codes other than 1, 2, 3, 4, 5, 6, 15, 16, 23: exception 01, illegal function.\n"
        "- A malformed frame (protocol id ≠ 0, MBAP length outside 2..254, truncated PDU): that "
        "connection is closed; other clients carry on.\n"
        "\n## Result handshake\n\n"
        + HANDSHAKE_DIAGRAM
        + "\n## Reading results with mbpoll\n\n"
        + MBPOLL_SNIPPET
    )
