from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.fieldbus.base import FieldbusValueError
from edge.fieldbus.registers import (
    BY_NAME,
    REGISTERS,
    encode,
    render_doc,
    value_from_words,
    words_from_32,
)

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
    }


def test_cli_bad_options_are_clear() -> None:
    out = CliRunner().invoke(app, ["registers", "--json", "--doc"])
    assert out.exit_code == 2
    assert "error: --json and --doc are alternatives; pick one" in out.output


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
