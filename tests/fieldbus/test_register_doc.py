"""The code tables and the tag-import forms of the register map, generated from the one table."""

from __future__ import annotations

import csv
import io

from typer.testing import CliRunner

from edge.cli import app
from edge.faults import FaultCode
from edge.fieldbus.register_doc import KEPWARE_COLUMNS, code_tables, kepware_address, render_csv, render_doc
from edge.fieldbus.registers import BY_NAME, REGISTERS, STATUS_BITS
from edge.packml import Command, CommandRefusal, State
from edge.results import ReasonCode


def test_every_code_of_every_enum_is_in_the_tables() -> None:
    tables = code_tables()
    for f in FaultCode:
        assert f"| {int(f)} | `{f.name.lower()}`: {f.text} |" in tables
    for r in ReasonCode:
        assert f"| {int(r)} | `{r.slug}`: {r.text} |" in tables
    for c in Command:
        assert f"| {int(c)} | {c.name.title()} |" in tables
    for s in State:
        assert f"| {int(s)} | {s.name.title()} |" in tables
    for b, n, t in STATUS_BITS:
        assert f"| {b} | `{n}`: {t} |" in tables
    for refusal in CommandRefusal:
        assert f"`{refusal.name.lower()}`: {refusal.text}" in tables
    assert "| 100 | bag arrived (trigger) |" in tables
    assert "| 201 | `axis_stall`: the axis stalled: its position stopped progressing |" in tables
    assert tables in render_doc()


def test_registers_command_shows_the_code_tables() -> None:
    out = CliRunner().invoke(app, ["registers"])
    assert out.exit_code == 0, out.output
    assert out.output.endswith(code_tables())
    assert "### Fault codes" in out.output and "### Reason codes" in out.output


def test_csv_is_a_kepware_tag_import() -> None:
    out = CliRunner().invoke(app, ["registers", "--csv"])
    assert out.exit_code == 0, out.output
    assert render_csv().endswith("\r\n")  # RFC 4180 line ends (the test runner's output has \n)
    assert out.output.replace("\r\n", "\n") == render_csv().replace("\r\n", "\n")
    rows = list(csv.DictReader(io.StringIO(out.output)))
    assert tuple(rows[0]) == KEPWARE_COLUMNS
    assert [r["Tag Name"] for r in rows] == [r.name for r in REGISTERS]
    by = {r["Tag Name"]: r for r in rows}
    assert by["heartbeat"] | {} == {
        "Tag Name": "heartbeat", "Address": "400001", "Data Type": "Word", "Respect Data Type": "1",
        "Client Access": "RO", "Scan Rate": "100", "Scaling": "", "Raw Low": "", "Raw High": "",
        "Scaled Low": "", "Scaled High": "", "Scaled Data Type": "", "Clamp Low": "", "Clamp High": "",
        "Eng Units": "", "Description": "Counts up once a second, wraps 65535 -> 0", "Negate Value": "0",
    }  # fmt: skip
    length = by["length_01mm"]
    assert (length["Address"], length["Scaling"], length["Raw High"], length["Scaled High"]) == (
        "400009", "Linear", "65535", "6553.5",
    )  # fmt: skip
    assert (length["Scaled Data Type"], length["Eng Units"]) == ("Float", "mm")
    assert (by["length_mm"]["Data Type"], by["tracking_id"]["Data Type"]) == ("Float", "DWord")
    assert (by["command"]["Client Access"], by["plc_tracking_id"]["Address"]) == ("R/W", "400105")
    assert (by["ready"]["Address"], by["ready"]["Data Type"]) == ("100001", "Boolean")
    assert by["bag_arrived"]["Address"] == "000001"
    assert all(row["Description"].isascii() for row in rows), "Kepware imports plain ASCII descriptions"


def test_kepware_addresses_are_one_based_with_the_table_prefix() -> None:
    assert kepware_address(BY_NAME["register_map_version"]) == "400040"
    assert kepware_address(BY_NAME["clock_synced"]) == "100007"


def test_csv_refuses_to_be_combined_with_other_forms() -> None:
    out = CliRunner().invoke(app, ["registers", "--csv", "--json"])
    assert out.exit_code == 2
    assert "error: --json, --csv and --doc are alternatives; pick one" in out.output
    assert "Traceback" not in out.output
