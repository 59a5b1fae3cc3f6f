"""The register map for people and tag importers, generated from `edge.fieldbus.registers` and the
code enums: `edge registers` (Markdown, ``--json``, ``--csv``) and docs/register-map.md (``--doc``).

Every code table (states, commands, reasons, faults, status bits, ...) is rendered from the enum or
table that defines it, so the doc cannot drift from what the station sends.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable

from edge.faults import FaultCode
from edge.fieldbus.base import ArrivalRefusal
from edge.fieldbus.registers import (
    BY_NAME,
    COMMAND_BLOCK_START,
    COMMAND_RESULTS,
    REGISTER_MAP_VERSION,
    REGISTERS,
    RESULT_BLOCK_COUNT,
    RESULT_BLOCK_START,
    RESULT_FLAGS,
    STATUS_BITS,
    TRIGGER_COMMAND,
    Register,
    WordOrder,
)
from edge.packml import Command, CommandRefusal, State, UnitMode
from edge.results import Evidence, ReasonCode, ResultStatus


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


# --- code tables ------------------------------------------------------------------------------------


def _table(title: str, where: str, head: tuple[str, str], rows: Iterable[tuple[object, str]]) -> str:
    lines = [f"### {title}", "", where, "", f"| {head[0]} | {head[1]} |", "|---:|---|"]
    lines += [f"| {code} | {text} |" for code, text in rows]
    return "\n".join(lines) + "\n"


def code_tables() -> str:
    """Every code the registers carry, one Markdown table each, from the enums that define them."""
    commands = [(int(c), c.name.title()) for c in Command] + [(TRIGGER_COMMAND, "bag arrived (trigger)")]
    parts = [
        _table("PackML states", "`packml_state` (PackTags StateCurrent)", ("Value", "State"),
               ((int(s), s.name.title()) for s in State)),
        _table("Commands", "`command` (PackTags CntrlCmd, and the trigger); `last_command`",
               ("Value", "Command"), commands),
        _table("Unit modes", "`unit_mode`", ("Value", "Mode"), ((int(m), m.name.title()) for m in UnitMode)),
        _table("Status bits", "`status_bits` (bit n = value 2ⁿ) and discrete inputs 0..6", ("Bit", "Meaning"),
               ((b, f"`{n}`: {t}") for b, n, t in STATUS_BITS)),
        _table("Result status", "`result_status`", ("Value", "Status"),
               ((s.code, s.slug) for s in ResultStatus)),
        _table("Reason codes", "`reason_code`", ("Value", "Reason"),
               ((int(r), f"`{r.slug}`: {r.text}") for r in ReasonCode)),
        _table("Evidence", "`length_evidence`, `width_evidence`, `height_evidence`", ("Value", "Evidence"),
               ((int(e), f"`{e.slug}`") for e in Evidence)),
        _table("Fault codes", "`fault_code` (1xx: a permissive dropped; 2xx: the axis; 3xx: the station)",
               ("Value", "Fault"), ((int(f), f"`{f.name.lower()}`: {f.text}") for f in FaultCode)),
        _table("Result flags", "`result_flags`", ("Bit", "Meaning"),
               ((b, f"`{n}`: {t}") for b, n, t in RESULT_FLAGS)),
        _table("Command results", "`last_command_result`", ("Value", "Result"), COMMAND_RESULTS),
        _table("Command refusals", "`last_command_reason`", ("Value", "Reason"),
               ((int(r), f"`{r.name.lower()}`: {r.text}") for r in CommandRefusal)),
        _table("Arrival refusals", "`last_arrival_refusal`", ("Value", "Reason"),
               ((int(r), f"`{r.name.lower()}`: {r.text}") for r in ArrivalRefusal)),
    ]  # fmt: skip
    return "\n".join(parts)


# --- tag import -------------------------------------------------------------------------------------

#: Kepware KEPServerEX tag CSV columns (its documented import set, in its order).
KEPWARE_COLUMNS = (
    "Tag Name", "Address", "Data Type", "Respect Data Type", "Client Access", "Scan Rate", "Scaling",
    "Raw Low", "Raw High", "Scaled Low", "Scaled High", "Scaled Data Type", "Clamp Low", "Clamp High",
    "Eng Units", "Description", "Negate Value",
)  # fmt: skip
_KEPWARE_TYPE = {
    "uint16": "Word", "int16": "Short", "uint32": "DWord", "int32": "Long", "float32": "Float",
    "bool": "Boolean",
}  # fmt: skip
_KEPWARE_PREFIX = {"coil": 0, "discrete": 100000, "input": 300000, "holding": 400000}
_ASCII = str.maketrans({"→": "->", "×": "x", "–": "-", "ⁿ": "^n"})


def kepware_address(reg: Register) -> str:
    """The Modbus driver's 6-digit, 1-based address (holding 0 is 400001, coil 0 is 000001)."""
    return f"{_KEPWARE_PREFIX[reg.table] + reg.address + 1:06d}"


_FLOAT = ("Float", "0", "0")  # scaled data type, clamp low, clamp high


def _kepware_row(reg: Register) -> list[str]:
    scaled = reg.scale != 1 and reg.type in ("uint16", "int16")
    raw_hi = 65535 if reg.type == "uint16" else 32767
    raw_lo = 0 if reg.type == "uint16" else -32768
    scaling = (
        ["Linear", str(raw_lo), str(raw_hi), f"{raw_lo / reg.scale:g}", f"{raw_hi / reg.scale:g}", *_FLOAT]
        if scaled
        else ["", "", "", "", "", "", "", ""]
    )
    return [
        reg.name,
        kepware_address(reg),
        _KEPWARE_TYPE[reg.type],
        "1",
        "R/W" if reg.access == "rw" else "RO",
        "100",
        *scaling,
        reg.unit,
        reg.description.translate(_ASCII),
        "0",
    ]


def render_csv() -> str:
    """`edge registers --csv`: one Kepware tag per register (32-bit word order is a device setting)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\r\n")
    writer.writerow(KEPWARE_COLUMNS)
    for reg in REGISTERS:
        writer.writerow(_kepware_row(reg))
    return out.getvalue()


_BLOCK_LAST = RESULT_BLOCK_START + RESULT_BLOCK_COUNT - 1
_QUALITY_AT = BY_NAME["length_sigma_01mm"].address  # sigmas then evidence codes
_QUALITY_LAST = BY_NAME["height_evidence"].address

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
6. The ack is durable before `result_valid` drops: after your ack the result stays shown (valid 1,
   same sequence) until the station has committed the ack to its journal, a few milliseconds.  So a
   result is shown until acked and never after: once you have seen valid drop (or the next sequence)
   it is not shown again, even if the station restarts at that moment.
7. **A repeated sequence is a repeat.**  If the station stops after your ack reached it but before
   the journal had it, it shows the same result again after the restart, under the same sequence.
   Remember the last sequence you consumed: a result with that sequence is the one you have
   already; ack it again and do not count it twice (deploy/plc/FB_Dimensioner.st does this and
   counts such reads in `uiRepeats`).  Repeated acks while an ack is being journalled change nothing.
"""


MBPOLL_SNIPPET = f"""\
```sh
# Holding registers {RESULT_BLOCK_START}..{_BLOCK_LAST}, 0-based addresses (-0), unit 1, poll once (-1):
mbpoll -m tcp -a 1 -t 4 -0 -r {RESULT_BLOCK_START} -c {RESULT_BLOCK_COUNT} -1 -p 502 127.0.0.1
# L, W, H and volume as float32 (ABCD = big-endian word order, -B), registers 11..18:
mbpoll -m tcp -a 1 -t 4:float -B -0 -r 11 -c 4 -1 -p 502 127.0.0.1
# 1-sigma uncertainty of L, W, H (0.1 mm), then their evidence codes ({_QUALITY_AT}..{_QUALITY_LAST}):
mbpoll -m tcp -a 1 -t 4 -0 -r {_QUALITY_AT} -c {_QUALITY_LAST - _QUALITY_AT + 1} -1 -p 502 127.0.0.1
# The tracking ID and the timestamp of the result shown (uint32 pairs 27..30):
mbpoll -m tcp -a 1 -t 4:int -B -0 -r 27 -c 2 -1 -p 502 127.0.0.1
# A bag with tracking ID 4711: the ID (104..105, high word first for ABCD), then the trigger (100):
mbpoll -m tcp -a 1 -t 4 -0 -r 104 -p 502 127.0.0.1 0 4711
mbpoll -m tcp -a 1 -t 4 -0 -r 100 -p 502 127.0.0.1 100
# Acknowledge sequence 7 (write holding register 101), then send Start (2) to the command word (100):
mbpoll -m tcp -a 1 -t 4 -0 -r 101 -p 502 127.0.0.1 7
mbpoll -m tcp -a 1 -t 4 -0 -r 100 -p 502 127.0.0.1 2
```

For a CDAB-configured station drop `-B`.  The station listens on 127.0.0.1 unless `[modbus] bind_host`
says otherwise, and only clients in `allow_clients` get an answer.
"""


_TRACK = BY_NAME["plc_tracking_id"].address
_TRACK_OUT = BY_NAME["tracking_id"].address
_FEEDBACK_AT = BY_NAME["command_count"].address

RESULT_PARTS = f"""\
- **Tracking ID.**  Write your own ID for a bag (uint32, 0 = none) into `plc_tracking_id`
  ({_TRACK}–{_TRACK + 1}) before the trigger, or in the same request (FC16 {COMMAND_BLOCK_START}..{_TRACK + 1}
  with `command` = {TRIGGER_COMMAND}).  The station takes it with the trigger (it reads back 0), journals it
  with the bag, and returns it in `tracking_id` ({_TRACK_OUT}–{_TRACK_OUT + 1}) with that bag's result.  A
  trigger with no ID written gets 0.  `sequence` stays the handshake's key; the tracking ID tells you
  which of your items the result belongs to.
- **Timestamp.**  `result_time_s` is when the result became final in the journal, in Unix seconds
  (UTC).  `result_flags` bit 0 (`clock_unsynced`) says the clock was not NTP-synchronised at that
  moment (a Pi has no real-time clock: see docs/deployment.md); bit 1 says the result was journalled
  by a release that did not record it.  Status bit 6 (`clock_synced`) is the clock's state now.
- **Quality.**  `length_sigma_01mm`..`height_sigma_01mm` carry each dimension's 1-sigma uncertainty
  (0.1 mm; 0 when not known) and the evidence registers what it rests on.
- **Command feedback.**  Every command judged (from Modbus, OPC UA or the CLI) counts up
  `command_count` ({_FEEDBACK_AT}) and sets `last_command`, `last_command_result` (1 accepted, 2 refused) and
  `last_command_reason`.  A command refused by the PackML rules (e.g. Start in Aborted) is written
  without a Modbus exception and reported here within one status period; a value that is not a
  command is refused with exception 03 and reported here at once.
- **Versions.**  `version_major`..`version_patch` are the station software's version and
  `register_map_version` this map's ({REGISTER_MAP_VERSION}).  Registers are only added at the end of a block:
  version 2 added holding 27..39 and {_TRACK}..{_TRACK + 1}, version 3 added 40..43; no address ever moved.
- **Arrivals.**  The station holds one bag at a time.  A trigger (command {TRIGGER_COMMAND}, the
  `bag_arrived` coil, the photo-eye or SCADA's Trigger) while a bag is held (its cycle runs, or its
  result waits for your ack), or within `[cycle] arrival_debounce_s` of the last trigger taken, is
  refused: `arrivals_refused` counts up and `last_arrival_refusal` says why; no cycle starts.  A
  trigger taken is journalled first, then `arrival_count` counts up: that is your acknowledgement
  that the bag is in the station's books (a crash after it loses nothing).  Send the next bag when
  `ready` (status bit 0) is set.  Refused photo-eye arrivals also count in `photo_eye_chatter`.
"""

SERVER_RULES = """\
## Unit ID

The server answers one unit ID, `[modbus] unit_id` (default 1; 1..247, the Modbus serial range, or 255).
A request to any other unit ID gets exception 0B (gateway target device failed to respond), which
is what a Modbus TCP gateway answers for a device that is not behind it, and changes nothing.  Unit
ID 255 is also answered while `[modbus] answer_unit_255 = true` (the default): the Modbus TCP
implementation guide uses 0xFF for "the server itself" when no gateway is involved.  Unit ID 0 (a
broadcast on a serial line) is refused like any other.

## Device identification (FC43 / MEI 14)

Read Device Identification answers basic and regular categories (read codes 1 and 2, and 4 for one
object); conformity level 0x82.  Objects: 0 VendorName, 1 ProductCode, 2 MajorMinorRevision (the
software version), 4 ProductName, 5 ModelName (3, VendorUrl, is not offered: no URL is published).
Extended objects (read code 3) are not offered: the answer holds the regular ones.  An unknown
object id asked with read code 4 gets exception 02; an unknown read code exception 03; another MEI
type exception 01.
"""

IMPORT_TEXT = """\
## Tag import

- `edge registers --csv`: one row per register in Kepware KEPServerEX's tag CSV format, with its
  documented columns (Tag Name, Address, Data Type, Respect Data Type, Client Access, Scan Rate,
  Scaling, Raw Low, Raw High, Scaled Low, Scaled High, Scaled Data Type, Clamp Low, Clamp High, Eng
  Units, Description, Negate Value).  Addresses are the Modbus driver's 6-digit 1-based form
  (holding 0 is 400001, discrete input 0 is 100001, coil 0 is 000001); the 0.1 mm registers come
  with linear scaling to mm.  Word order is a device property in Kepware ("First word low in 32-bit
  data types"): off for ABCD, on for CDAB.  Import it under a channel's device (Modbus TCP/IP
  Ethernet driver).
- `edge registers --json`: the same rows as JSON (name, table, 0-based address, type, scale, unit,
  access, word order, description), for scripts that generate a Codesys or TIA Portal variable list.
- deploy/plc/FB_Dimensioner.st: an IEC 61131-3 function block that reads the result block, checks
  the sequence, copies L/W/H and the tracking ID, writes the ack and watches the heartbeat.  Codesys
  and TIA Portal (SCL) take Structured Text sources; see deploy/plc/README.md.
"""


def render_doc() -> str:
    """docs/register-map.md, generated: `edge registers --doc > docs/register-map.md`."""
    return (
        "# Modbus register map\n\n"
        "<!-- Generated from edge/fieldbus/registers.py by `edge registers --doc`; "
        "do not edit by hand. -->\n\n"
        "Addresses are 0-based (the number on the wire; add 1 for 1-based tools, 40001 for the classic "
        "holding-register notation).  32-bit values use ABCD word order (high word first: big-endian, "
        "as Siemens S7 reads a REAL or DINT) unless `[modbus] word_order = "
        '"CDAB"` is configured (word-swapped, the Modicon/Schneider habit); bytes within a word are always '
        "big-endian.  A value stored with scale *s* "
        "holds *value × s* (so 12345 in `length_01mm` is 1234.5 mm).  "
        f"Register map version {REGISTER_MAP_VERSION}.\n\n"
        + render_markdown()
        + "\n## What the result carries\n\n"
        + RESULT_PARTS
        + "\n## Codes\n\n"
        + code_tables()
        + "\n## Exceptions\n\n"
        "- Writing a read-only register (or an address not in the map): exception 02, illegal data address; "
        "nothing changes.\n"
        "- A `command` value that is not in the list, or a coil value other than 0/1: exception 03, "
        "illegal data value.\n"
        "- Function codes other than 1, 2, 3, 4, 5, 6, 15, 16, 23 and 43/14: exception 01, "
        "illegal function.\n"
        "- A unit ID other than the configured one: exception 0B (see below).\n"
        "- A write (FC 5, 6, 15, 16, 23) from a client outside `[modbus] write_clients` (the PLC's "
        "address; other allowed clients may only read): exception 01, illegal function; nothing "
        "changes (docs/fieldbus.md).\n"
        "- A malformed frame (protocol id ≠ 0, MBAP length outside 2..254, truncated PDU): that "
        "connection is closed; other clients carry on.\n\n"
        + SERVER_RULES
        + "\n## Result handshake\n\n"
        + HANDSHAKE_DIAGRAM
        + "\n## Reading results with mbpoll\n\n"
        + MBPOLL_SNIPPET
        + "\n"
        + IMPORT_TEXT
    )
