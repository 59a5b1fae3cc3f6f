from __future__ import annotations

import asyncio
import grp
import json
import os
import socket
import stat
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from edge.maintenance.control import (
    ControlClient,
    ControlError,
    ControllerNotRunning,
    ControlServer,
    socket_path_for,
)
from tests.maintenance.fakes import FakeController

pytestmark = pytest.mark.anyio


@pytest.fixture
async def served(tmp_path: Path) -> AsyncIterator[tuple[ControlServer, FakeController]]:
    fake = FakeController()
    server = ControlServer(fake, tmp_path / "run" / "control.sock", max_line_bytes=1024)
    async with server:
        yield server, fake


async def _raw(path: Path, payload: bytes) -> list[dict]:  # type: ignore[type-arg]
    reader, writer = await asyncio.open_unix_connection(str(path))
    writer.write(payload)
    await writer.drain()
    writer.write_eof()
    lines = []
    while line := await reader.readline():
        lines.append(json.loads(line))
    writer.close()
    return lines


async def test_status_round_trip(served: tuple[ControlServer, FakeController]) -> None:
    server, fake = served
    doc = await ControlClient(server.path).call("status")
    assert doc == {
        "state": "Idle",
        "unit_mode": "Production",
        "rail": {"angle_deg": 0.0},
        "counters": {"ok": 3},
    }
    assert fake.calls == [("status", None)]


async def test_commands_reach_the_handler_with_their_arguments(
    served: tuple[ControlServer, FakeController],
) -> None:
    server, fake = served
    client = ControlClient(server.path)
    await client.call("set_unit_mode", mode="Maintenance")
    await client.call("home")
    await client.call("jog", angle_deg=30)
    assert await client.call("capture", out_dir="/var/lib/edge/captures/c1") == "/var/lib/edge/captures/c1"
    assert await client.call("command", command="clear") == {
        "command": "Clear",
        "from": "Aborted",
        "state": "Stopped",
    }
    assert fake.calls == [
        ("set_unit_mode", "Maintenance"),
        ("home", None),
        ("jog", 30.0),
        ("capture", "/var/lib/edge/captures/c1"),
        ("command", "clear"),
    ]
    assert isinstance(fake.calls[2][1], float)


async def test_controller_refusal_is_a_structured_error(served: tuple[ControlServer, FakeController]) -> None:
    server, _ = served
    # The controller's message whole, with no second prefix, and its hint beside it.
    with pytest.raises(ControlError, match=r"^jog needs unit mode Maintenance \(now Production\)$") as ei:
        await ControlClient(server.path).call("jog", angle_deg=10.0)
    assert ei.value.code == "refused"
    assert ei.value.hint == "run `edge unit-mode maintenance`, then `edge jog`"
    replies = await _raw(server.path, b'{"id": 3, "method": "command", "params": {"command": "start"}}\n')
    assert replies[0]["error"] == {
        "code": "refused",
        "message": "command Start is not legal in state Aborted",
        "hint": "run `edge clear`",
    }


async def test_handler_bug_is_reported_and_the_server_survives(
    served: tuple[ControlServer, FakeController],
) -> None:
    server, fake = served
    fake.explode = True
    with pytest.raises(ControlError, match="status failed: ZeroDivisionError: division by zero") as ei:
        await ControlClient(server.path).call("status")
    assert ei.value.code == "internal"
    fake.explode = False
    assert (await ControlClient(server.path).call("status"))["state"] == "Idle"


@pytest.mark.parametrize(
    ("payload", "code", "message"),
    [
        (b"this is not json\n", "bad_request", "request is not JSON (Expecting value at column 1)"),
        (b"[1, 2]\n", "bad_request", "request must be a JSON object"),
        (b'{"params": {}}\n', "bad_request", "request needs a string 'method'"),
        (
            b'{"method": "explode"}\n',
            "unknown_method",
            "unknown method 'explode' (known: status, home, jog, capture, command, set_unit_mode)",
        ),
        (
            b'{"method": "jog", "params": {"angle_deg": "ten"}}\n',
            "bad_params",
            "jog: angle_deg must be a finite number, got 'ten'",
        ),
        (
            b'{"method": "jog", "params": {"angle_deg": true}}\n',
            "bad_params",
            "jog: angle_deg must be a finite number, got True",
        ),
        (b'{"method": "jog", "params": {}}\n', "bad_params", "jog: missing parameter 'angle_deg'"),
        (
            b'{"method": "jog", "params": {"angle_deg": 1, "speed": 2}}\n',
            "bad_params",
            "jog: unexpected parameter 'speed'",
        ),
        (
            b'{"method": "capture", "params": {"out_dir": 5}}\n',
            "bad_params",
            "capture: out_dir must be a non-empty string, got 5",
        ),
        (b'{"method": "home", "params": [1]}\n', "bad_params", "home: 'params' must be an object"),
        (b'{"method": "command", "params": {}}\n', "bad_params", "command: missing parameter 'command'"),
        (
            b'{"method": "command", "params": {"command": 9}}\n',
            "bad_params",
            "command: command must be a non-empty string, got 9",
        ),
        (b"\xff\xfe\n", "bad_request", "request is not UTF-8"),
    ],
)
async def test_bad_requests_get_an_error_reply_and_the_server_lives_on(
    served: tuple[ControlServer, FakeController], payload: bytes, code: str, message: str
) -> None:
    server, fake = served
    replies = await _raw(server.path, payload + b'{"id": 7, "method": "status"}\n')
    assert replies[0] == {"id": None, "ok": False, "error": {"code": code, "message": message}}
    assert replies[1]["id"] == 7 and replies[1]["ok"] is True  # same connection still served
    assert fake.calls == [("status", None)]


async def test_oversized_line_is_refused_and_the_server_lives_on(
    served: tuple[ControlServer, FakeController],
) -> None:
    server, _ = served
    replies = await _raw(server.path, b'{"method": "status", "pad": "' + b"x" * 5000 + b'"}\n')
    assert replies == [
        {"id": None, "ok": False, "error": {"code": "too_large", "message": "request longer than 1024 bytes"}}
    ]
    assert (await ControlClient(server.path).call("status"))["state"] == "Idle"


async def test_socket_is_group_only(served: tuple[ControlServer, FakeController]) -> None:
    server, _ = served
    mode = server.path.stat().st_mode
    assert stat.S_ISSOCK(mode)
    assert stat.S_IMODE(mode) == 0o660


async def test_socket_goes_to_the_configured_group(tmp_path: Path) -> None:
    group = grp.getgrgid(os.getgid()).gr_name
    async with ControlServer(FakeController(), tmp_path / "c.sock", group=group) as server:
        assert server.path.stat().st_gid == os.getgid()


async def test_unknown_group_is_named(tmp_path: Path) -> None:
    with pytest.raises(ControlError, match="control socket group 'no-such-group-xyz' does not exist"):
        await ControlServer(FakeController(), tmp_path / "c.sock", group="no-such-group-xyz").start()
    assert not (tmp_path / "c.sock").exists()


async def test_no_server_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "control.sock"
    with pytest.raises(ControllerNotRunning, match=f"^controller not running at {path}$") as ei:
        await ControlClient(path).call("status")
    assert ei.value.hint is not None and ei.value.hint.startswith("`systemctl status edge`")


async def test_stale_socket_is_replaced_but_a_live_one_is_not(tmp_path: Path) -> None:
    path = tmp_path / "control.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # the file stays, nobody listens: a crashed controller
    with pytest.raises(ControllerNotRunning):
        await ControlClient(path).call("status")
    async with ControlServer(FakeController(), path):
        with pytest.raises(ControlError, match="another controller is already listening here"):
            await ControlServer(FakeController(), path).start()
        assert (await ControlClient(path).call("status"))["state"] == "Idle"
    assert not path.exists()  # cleaned up on close


async def test_regular_file_in_the_way_is_not_deleted(tmp_path: Path) -> None:
    path = tmp_path / "control.sock"
    path.write_text("precious")
    with pytest.raises(ControlError, match="exists and is not a socket"):
        await ControlServer(FakeController(), path).start()
    assert path.read_text() == "precious"


async def test_slow_controller_times_out_on_the_client(tmp_path: Path) -> None:
    class Slow(FakeController):
        async def home(self) -> None:
            await asyncio.sleep(5)

    async with ControlServer(Slow(), tmp_path / "c.sock") as server:
        with pytest.raises(ControlError, match=r"home: no reply from the controller within 0\.2 s") as ei:
            await ControlClient(server.path, timeout_s=0.2).call("home")
        assert ei.value.code == "timeout"
        assert ei.value.hint == (
            "`edge status` shows whether it is still at it; give a slow home more with --timeout"
        )


def test_default_socket_path_is_in_the_state_dir() -> None:
    assert socket_path_for(None, "/var/lib/edge") == Path("/var/lib/edge/control.sock")
    assert socket_path_for("/run/edge/control.sock", "/var/lib/edge") == Path("/run/edge/control.sock")


async def test_server_from_config(tmp_path: Path) -> None:
    from edge.config import config_from_dict

    group = grp.getgrgid(os.getgid()).gr_name
    cfg = config_from_dict(
        {"station": {"state_dir": str(tmp_path)}, "control": {"group": group, "max_request_bytes": 512}}
    )
    async with ControlServer.from_config(FakeController(), cfg.control, cfg.station.state_dir) as server:
        assert server.path == tmp_path / "control.sock"
        assert server.group == group and server.max_line_bytes == 512
        assert (await ControlClient(server.path).call("status"))["state"] == "Idle"
