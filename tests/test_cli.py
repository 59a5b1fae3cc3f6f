"""The `edge` command itself: every help text survives Rich's markup, and shell completion is on."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import typer
from rich.text import Text
from typer.testing import CliRunner

from edge.cli import app


def _commands(cmd: Any, path: tuple[str, ...] = ("edge",)) -> Iterator[tuple[tuple[str, ...], Any]]:
    yield path, cmd
    for name, sub in getattr(cmd, "commands", {}).items():
        yield from _commands(sub, (*path, name))


def test_no_help_text_loses_a_bracket_to_rich_markup() -> None:
    """`[modbus]` in a help text is a Rich style tag unless escaped (`\\[modbus]`): it vanished."""
    eaten = []
    for path, cmd in _commands(typer.main.get_command(app)):
        texts = [cmd.help or "", *(getattr(p, "help", None) or "" for p in cmd.params)]
        for text in texts:
            if Text.from_markup(text).plain != text.replace("\\[", "["):
                eaten.append((" ".join(path), text))
    assert eaten == []


def test_fieldbus_serve_help_shows_its_config_sections() -> None:
    res = CliRunner().invoke(app, ["fieldbus", "serve", "--help"], env={"COLUMNS": "120"})
    assert res.exit_code == 0
    assert "Override [modbus] port." in res.stdout and "Override [opcua] port." in res.stdout


def test_shell_completion_is_offered() -> None:
    res = CliRunner().invoke(app, ["--help"], env={"COLUMNS": "120"})
    assert "--install-completion" in res.stdout and "--show-completion" in res.stdout
