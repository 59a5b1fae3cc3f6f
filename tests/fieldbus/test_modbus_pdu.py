from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.fieldbus.base import StationStatus
from edge.fieldbus.modbus_pdu import MalformedFrame, RegisterImage, handle_pdu, parse_mbap
from edge.fieldbus.registers import BY_NAME, RESULT_BLOCK_COUNT, RESULT_BLOCK_START, value_from_words
from edge.packml import State
from tests.fieldbus.helpers import result


def _read(fc: int, address: int, count: int) -> bytes:
    return struct.pack(">BHH", fc, address, count)


def test_result_values_land_scaled_and_in_word_order() -> None:
    for order in ("ABCD", "CDAB"):
        img = RegisterImage(order)  # type: ignore[arg-type]
        img.show_result(result(7, length_mm=612.34))
        resp, _, refused = handle_pdu(_read(3, 0, 21), img)
        assert refused is None
        words = struct.unpack(">21H", resp[2:])
        assert words[5] == 7
        assert words[8] == 6123
        assert value_from_words(words[11:13], "float32", order) == pytest.approx(612.34, abs=1e-4)  # type: ignore[arg-type]
        assert value_from_words(words[19:21], "uint32", order) == 4217  # type: ignore[arg-type]
    abcd, cdab = RegisterImage("ABCD"), RegisterImage("CDAB")
    abcd.set("length_mm", 612.34)
    cdab.set("length_mm", 612.34)
    a = BY_NAME["length_mm"].address
    assert [abcd.holding[a], abcd.holding[a + 1]] == [cdab.holding[a + 1], cdab.holding[a]]


def test_write_to_read_only_register_is_exception_02_and_changes_nothing() -> None:
    img = RegisterImage()
    img.show_result(result(3))
    before = dict(img.holding)
    resp, writes, why = handle_pdu(struct.pack(">BHH", 6, 8, 1), img)
    assert resp == bytes([0x86, 0x02])
    assert writes == []
    assert why == "length_01mm (holding 8) is read-only"
    # A multi-register write that straddles writable and read-only registers changes none of them.
    resp, _, why = handle_pdu(struct.pack(">BHHB2H", 16, 99, 2, 4, 0, 3), img)
    assert (resp, why) == (bytes([0x90, 0x02]), "holding 99 is not in the map")
    resp, _, _ = handle_pdu(struct.pack(">BHHB2H", 16, 20, 2, 4, 1, 1), img)
    assert resp == bytes([0x90, 0x02])
    assert img.holding == before


def test_unknown_function_code_is_exception_01() -> None:
    img = RegisterImage()
    for fc in (7, 8, 0x41):
        resp, _, why = handle_pdu(bytes([fc, 0, 0, 0, 1]), img)
        assert resp == bytes([fc | 0x80, 0x01])
        assert why == f"function code {fc} is not supported"


def test_unmapped_addresses_and_bad_quantities() -> None:
    img = RegisterImage()
    after_block = RESULT_BLOCK_START + RESULT_BLOCK_COUNT  # the first holding register past the results
    assert handle_pdu(_read(3, after_block, 1), img)[0] == bytes([0x83, 0x02])
    assert handle_pdu(_read(3, RESULT_BLOCK_START, RESULT_BLOCK_COUNT + 1), img)[0] == bytes([0x83, 0x02])
    assert handle_pdu(_read(3, RESULT_BLOCK_START, RESULT_BLOCK_COUNT), img)[2] is None
    assert handle_pdu(_read(3, 0, 0), img)[0] == bytes([0x83, 0x03])
    assert handle_pdu(_read(3, 0, 126), img)[0] == bytes([0x83, 0x03])
    assert handle_pdu(_read(4, 0, 1), img)[0] == bytes([0x84, 0x02])
    assert handle_pdu(_read(1, 1, 1), img)[0] == bytes([0x81, 0x02])


def test_unknown_command_value_is_exception_03() -> None:
    img = RegisterImage()
    resp, writes, why = handle_pdu(struct.pack(">BHH", 6, 100, 42), img)
    assert resp == bytes([0x86, 0x03])
    assert writes == []
    assert why == "command 42 is not a known command"
    assert img.get("command") == 0


def test_coil_value_must_be_ff00_or_0000() -> None:
    img = RegisterImage()
    assert handle_pdu(struct.pack(">BHH", 5, 0, 0x1234), img)[0] == bytes([0x85, 0x03])
    resp, writes, _ = handle_pdu(struct.pack(">BHH", 5, 0, 0xFF00), img)
    assert resp == struct.pack(">BHH", 5, 0, 0xFF00)
    assert [(w.register.name, w.value) for w in writes] == [("bag_arrived", 1)]


def test_discrete_inputs_mirror_status_bits() -> None:
    img = RegisterImage()
    img.show_status(StationStatus(state=State.IDLE, ready=True, rig_homed=True), result_valid=True)
    resp, _, _ = handle_pdu(_read(2, 0, 6), img)
    assert resp == bytes([2, 1, 0b100101])
    assert img.get("status_bits") == 0b100101
    assert img.get("packml_state") == 4


def test_fc23_writes_then_reads() -> None:
    img = RegisterImage()
    pdu = struct.pack(">BHHHHB1H", 0x17, 101, 2, 102, 1, 2, 77)
    resp, writes, _ = handle_pdu(pdu, img)
    assert resp == bytes([0x17, 4]) + struct.pack(">2H", 0, 77)
    assert [w.register.name for w in writes] == ["plc_heartbeat"]


@pytest.mark.parametrize(
    "pdu",
    [
        b"",
        bytes([3, 0, 0]),  # truncated read
        bytes([3, 0, 0, 0, 1, 9]),  # trailing byte
        bytes([16, 0, 100, 0, 1, 2, 0]),  # byte count says 2, one byte follows
        bytes([15, 0, 0]),
        bytes([0x17, 0, 0, 0, 1]),
    ],
)
def test_structurally_broken_pdus_are_malformed(pdu: bytes) -> None:
    with pytest.raises(MalformedFrame):
        handle_pdu(pdu, RegisterImage())


@pytest.mark.parametrize(
    ("header", "message"),
    [
        (struct.pack(">HHHB", 1, 1, 6, 1), "MBAP protocol id is 1, Modbus uses 0"),
        (struct.pack(">HHHB", 1, 0, 1, 1), "MBAP length 1 is outside 2..254"),
        (struct.pack(">HHHB", 1, 0, 300, 1), "MBAP length 300 is outside 2..254"),
        (b"\x00\x01", "MBAP header is 2 bytes, expected 7"),
    ],
)
def test_bad_mbap_headers(header: bytes, message: str) -> None:
    with pytest.raises(MalformedFrame, match=message):
        parse_mbap(header)


@settings(max_examples=400, deadline=None)
@given(st.binary(min_size=0, max_size=260))
def test_any_pdu_bytes_get_an_answer_or_a_clean_malformed_error(pdu: bytes) -> None:
    img = RegisterImage()
    img.show_result(result(1))
    before = dict(img.holding)
    try:
        resp, writes, why = handle_pdu(pdu, img)
    except MalformedFrame:
        return
    assert resp, "every well-framed request gets a response"
    if resp[0] & 0x80:
        assert resp[1] in (1, 2, 3) and why and writes == []
        assert img.holding == before, "a refused request changes nothing"


@given(st.binary(min_size=7, max_size=7))
def test_any_mbap_header_parses_or_is_malformed(header: bytes) -> None:
    try:
        mbap = parse_mbap(header)
    except MalformedFrame:
        return
    assert mbap.protocol_id == 0 and 1 <= mbap.pdu_len <= 253
