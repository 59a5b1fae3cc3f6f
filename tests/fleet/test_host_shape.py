"""The primary host's modules keep their shape: the state machine does no I/O, and none of them
reaches into the station (its controller or its whole config)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import edge

FLEET = Path(edge.__file__).parent / "fleet"
HOST_MODULES = ("host", "record", "watch", "cli")
#: What a pure module must not import (I/O, threads, the event loop, the MQTT client).
IMPURE = {"asyncio", "aiomqtt", "paho", "sqlite3", "socket", "threading", "concurrent", "subprocess", "time"}


def _imports(module: str) -> set[str]:
    tree = ast.parse((FLEET / f"{module}.py").read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{alias.name}" for alias in node.names)
    return out


def test_the_host_state_machine_does_no_io() -> None:
    found = {name for name in _imports("host") if name.split(".")[0] in IMPURE}
    assert found == set()


@pytest.mark.parametrize("module", HOST_MODULES)
def test_no_host_module_imports_the_controller_or_the_station_config(module: str) -> None:
    found = {
        name
        for name in _imports(module)
        if name.startswith("edge.controller") or name in ("edge.config", "edge.config.StationConfig")
    }
    assert found == set(), f"edge/fleet/{module}.py imports {', '.join(sorted(found))}"
