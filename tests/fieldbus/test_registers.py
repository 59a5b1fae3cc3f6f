from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.fieldbus.base import FieldbusValueError
from edge.fieldbus.register_doc import HANDSHAKE_DIAGRAM, MBPOLL_SNIPPET, render_doc
from edge.fieldbus.registers import (
    BY_NAME,
    REGISTER_MAP_VERSION,
    REGISTERS,
    RESULT_BLOCK_COUNT,
    RESULT_BLOCK_START,
    encode,
    result_values,
    value_from_words,
    words_from_32,
)
from edge.results import DimensionQuality, Evidence, Quality, ReasonCode
from tests.fieldbus.helpers import QUALITY, result

DOC = Path(__file__).resolve().parents[2] / "docs" / "register-map.md"
KEYS = ["name", "table", "address", "type", "scale", "unit", "access", "word_order", "description"]


def test_doc_is_generated_from_the_table() -> None:
    assert DOC.read_text(encoding="utf-8") == render_doc(), (
        "docs/register-map.md is stale: run `python -m edge registers --doc > docs/register-map.md`"
    )


def test_json_has_exactly_the_issue_keys_and_values() -> None:
    out = CliRunner().invoke(app, ["registers", "--json"])
    assert out.exit_code == 0, out.output
    rows = json.loads(out.output)
    assert len(rows) == len(REGISTERS)
    for row in rows:
        assert list(row) == KEYS
        assert row["table"] in ("holding", "input", "coil", "discrete")
        assert row["type"] in ("uint16", "int16", "uint32", "int32", "float32")
        assert row["access"] in ("r", "rw")
        assert (row["word_order"] is None) == (row["type"] not in ("uint32", "int32", "float32"))
    by = {r["name"]: r for r in rows}
    assert by["length_01mm"] == {
        "name": "length_01mm", "table": "holding", "address": 8, "type": "uint16", "scale": 10, "unit": "mm",
        "access": "r", "word_order": None, "description": "Length in 0.1 mm steps",
    }  # fmt: skip
    assert by["length_mm"]["word_order"] == "ABCD"
    cdab = json.loads(CliRunner().invoke(app, ["registers", "--json", "--word-order", "CDAB"]).output)
    assert {r["word_order"] for r in cdab} == {None, "CDAB"}


def test_markdown_lists_every_register() -> None:
    out = CliRunner().invoke(app, ["registers"])
    assert out.exit_code == 0
    for r in REGISTERS:
        assert f"`{r.name}`" in out.output


def test_required_content_is_in_the_map() -> None:
    for name in (
        "heartbeat", "packml_state", "status_bits", "fault_code", "sequence", "length_01mm", "width_01mm",
        "height_01mm", "length_mm", "width_mm", "height_mm", "volume_l", "result_status", "reason_code",
        "cycle_time_ms", "command", "ack_sequence", "plc_heartbeat", "plc_conveyor_running",
    ):  # fmt: skip
        assert name in BY_NAME
    assert {r.name for r in REGISTERS if r.access == "rw" and r.table == "holding"} == {
        "command",
        "ack_sequence",
        "plc_heartbeat",
        "plc_conveyor_running",
        "plc_tracking_id",
    }


def test_cli_bad_options_are_clear() -> None:
    out = CliRunner().invoke(app, ["registers", "--json", "--doc"])
    assert out.exit_code == 2
    assert "error: --json, --csv and --doc are alternatives; pick one" in out.output


@pytest.mark.parametrize("order", ["ABCD", "CDAB"])
@pytest.mark.parametrize(
    ("value", "reg_type"), [(612.25, "float32"), (4_000_000_000, "uint32"), (-7, "int32")]
)
def test_32_bit_round_trip(order: str, value: float, reg_type: str) -> None:
    words = words_from_32(value, reg_type, order)  # type: ignore[arg-type]
    assert value_from_words(words, reg_type, order) == value  # type: ignore[arg-type]


def test_abcd_is_high_word_first() -> None:
    assert words_from_32(0x12345678, "uint32", "ABCD") == [0x1234, 0x5678]
    assert words_from_32(0x12345678, "uint32", "CDAB") == [0x5678, 0x1234]


def test_encode_refuses_values_that_do_not_fit() -> None:
    with pytest.raises(FieldbusValueError, match=r"register length_01mm: 7000.0 × 10 does not fit a uint16"):
        encode(BY_NAME["length_01mm"], 7000.0, "ABCD")
    with pytest.raises(FieldbusValueError, match="does not fit a uint32"):
        words_from_32(-1, "uint32", "ABCD")


#: Every address a PLC program may already read or write: these never move.
PINNED = {
    "heartbeat": 0, "packml_state": 1, "unit_mode": 2, "status_bits": 3, "fault_code": 4, "sequence": 5,
    "result_status": 6, "reason_code": 7, "length_01mm": 8, "width_01mm": 9, "height_01mm": 10,
    "length_mm": 11, "width_mm": 13, "height_mm": 15, "volume_l": 17, "cycle_time_ms": 19,
    "length_sigma_01mm": 21, "width_sigma_01mm": 22, "height_sigma_01mm": 23,
    "length_evidence": 24, "width_evidence": 25, "height_evidence": 26,
    "command": 100, "ack_sequence": 101, "plc_heartbeat": 102, "plc_conveyor_running": 103,
}  # fmt: skip


def test_no_existing_address_moves_and_the_quality_registers_follow_the_dimensions() -> None:
    assert {n: BY_NAME[n].address for n in PINNED} == PINNED
    assert (RESULT_BLOCK_START, RESULT_BLOCK_COUNT) == (0, 44)
    for d in ("length", "width", "height"):
        sigma, evidence = BY_NAME[f"{d}_sigma_01mm"], BY_NAME[f"{d}_evidence"]
        assert (sigma.table, sigma.type, sigma.scale, sigma.unit, sigma.access) == (
            "holding", "uint16", 10, "mm", "r",
        )  # fmt: skip
        assert sigma.description == f"{d.title()} 1-sigma uncertainty in 0.1 mm steps, 0 when not known"
        assert (evidence.table, evidence.type, evidence.scale, evidence.unit, evidence.access) == (
            "holding", "uint16", 1, "", "r",
        )  # fmt: skip
        assert evidence.description == f"What the {d} rests on: 0 none, 1 seen_face, 2 free_space, 3 model"


def test_code_lists_are_built_from_the_enums() -> None:
    assert BY_NAME["reason_code"].description == "Why not OK: " + ", ".join(
        f"{r.value} {r.slug}" for r in ReasonCode
    )
    assert BY_NAME["reason_code"].description.endswith("11 aborted, 12 low_confidence")
    assert all(f"{e.value} {e.slug}" in BY_NAME["length_evidence"].description for e in Evidence)


def test_quality_values_fill_the_registers_and_clip_a_huge_uncertainty() -> None:
    values = result_values(result(1, quality=QUALITY))
    assert {k: v for k, v in values.items() if "sigma" in k or "evidence" in k} == {
        "length_sigma_01mm": 1.2, "width_sigma_01mm": 0.8, "height_sigma_01mm": 3.46,
        "length_evidence": 1, "width_evidence": 1, "height_evidence": 2,
    }  # fmt: skip
    assert encode(BY_NAME["height_sigma_01mm"], values["height_sigma_01mm"], "ABCD") == [35]  # 0.1 mm steps
    huge = Quality(QUALITY.length, DimensionQuality(Evidence.MODEL, 1e9), QUALITY.height)
    values = result_values(result(2, quality=huge))
    assert values["width_sigma_01mm"] == 6553.5
    assert encode(BY_NAME["width_sigma_01mm"], values["width_sigma_01mm"], "ABCD") == [65535]
    assert values["width_evidence"] == 3


def test_a_result_without_quality_reads_zeros() -> None:
    values = result_values(result(1))
    for d in ("length", "width", "height"):
        assert (values[f"{d}_sigma_01mm"], values[f"{d}_evidence"]) == (0, 0)
    assert set(values) == {r.name for r in REGISTERS if r.table == "holding" and r.access == "r"} - {
        "heartbeat", "packml_state", "unit_mode", "status_bits", "fault_code", "command_count",
        "last_command", "last_command_result", "last_command_reason", "version_major", "version_minor",
        "version_patch", "register_map_version", "arrival_count", "arrivals_refused",
        "last_arrival_refusal", "photo_eye_chatter",
    }  # fmt: skip


def test_handshake_and_mbpoll_text_follow_the_block_size() -> None:
    assert "(FC3, 0..43)" in HANDSHAKE_DIAGRAM
    assert "# Holding registers 0..43," in MBPOLL_SNIPPET
    assert "-r 0 -c 44 " in MBPOLL_SNIPPET
    assert "codes (21..26):\nmbpoll -m tcp -a 1 -t 4 -0 -r 21 -c 6 " in MBPOLL_SNIPPET
    assert "0..26" not in render_doc() and "-c 27 " not in render_doc()


PINNED_V2 = {
    "tracking_id": 27, "result_time_s": 29, "result_flags": 31, "command_count": 32, "last_command": 33,
    "last_command_result": 34, "last_command_reason": 35, "version_major": 36, "version_minor": 37,
    "version_patch": 38, "register_map_version": 39, "plc_tracking_id": 104,
}  # fmt: skip


def test_map_version_2_only_appends_to_the_blocks() -> None:
    assert {n: BY_NAME[n].address for n in PINNED_V2} == PINNED_V2
    v1_last = max(BY_NAME[n].address + BY_NAME[n].width for n in PINNED) - 1  # 103
    assert all(BY_NAME[n].address > 26 for n in PINNED_V2 if BY_NAME[n].access == "r")
    assert BY_NAME["plc_tracking_id"].address > v1_last
    assert (BY_NAME["tracking_id"].type, BY_NAME["result_time_s"].type) == ("uint32", "uint32")
    assert BY_NAME["clock_synced"].table == "discrete" and BY_NAME["clock_synced"].address == 6


PINNED_V3 = {"arrival_count": 40, "arrivals_refused": 41, "last_arrival_refusal": 42, "photo_eye_chatter": 43}


def test_map_version_3_appends_the_arrival_registers_after_version_2() -> None:
    assert REGISTER_MAP_VERSION == 3
    assert {n: BY_NAME[n].address for n in PINNED_V3} == PINNED_V3
    assert {n: BY_NAME[n].address for n in PINNED_V2} == PINNED_V2
    v2_last = max(BY_NAME[n].address + BY_NAME[n].width for n in PINNED_V2 if BY_NAME[n].table == "holding"
                  and BY_NAME[n].access == "r") - 1  # fmt: skip
    assert all(BY_NAME[n].address > v2_last for n in PINNED_V3)
