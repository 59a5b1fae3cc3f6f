from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from edge.maintenance.sdnotify import SdNotifier, watchdog_interval_s, watchdog_loop


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    """A real datagram socket standing in for systemd's."""
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(2.0)
    yield str(path), sock
    sock.close()


def test_ready_watchdog_stopping_reach_the_socket(notify_socket: tuple[str, socket.socket]) -> None:
    path, sock = notify_socket
    n = SdNotifier(env={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("measuring")
    assert sock.recv(4096) == b"READY=1\nSTATUS=measuring"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"


def test_abstract_namespace_address() -> None:
    name = f"edge-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        assert SdNotifier(env={"NOTIFY_SOCKET": "@" + name}).ready()
        assert sock.recv(64) == b"READY=1"
    finally:
        sock.close()


def test_no_notify_socket_is_a_no_op() -> None:
    n = SdNotifier(env={})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.stopping() is False


def test_a_vanished_socket_is_logged_once_not_raised(tmp_path: Path) -> None:
    n = SdNotifier(env={"NOTIFY_SOCKET": str(tmp_path / "gone")})
    with capture_logs() as logs:
        assert n.watchdog() is False
        assert n.watchdog() is False
    assert [e["event"] for e in logs] == ["sd_notify failed"]


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "10000000"}, 5.0),
        ({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())}, 5.0),
        ({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval_is_half_of_watchdogsec(env: dict[str, str], expected: float | None) -> None:
    assert watchdog_interval_s(env) == expected


def test_watchdog_loop_pets_only_while_healthy(notify_socket: tuple[str, socket.socket]) -> None:
    path, sock = notify_socket
    health = iter([True, True, False, True])
    slept: list[float] = []

    async def fake_sleep(s: float) -> None:
        slept.append(s)
        if len(slept) == 4:
            raise asyncio.CancelledError

    async def run() -> None:
        with pytest.raises(asyncio.CancelledError):
            await watchdog_loop(
                SdNotifier(env={"NOTIFY_SOCKET": path}), 5.0, lambda: next(health), fake_sleep
            )

    with capture_logs() as logs:
        asyncio.run(run())
    sock.setblocking(False)
    got = []
    while True:
        try:
            got.append(sock.recv(64))
        except BlockingIOError:
            break
    assert got == [b"WATCHDOG=1"] * 3
    assert slept == [5.0] * 4
    assert [e["event"] for e in logs] == [
        "watchdog petting withheld: controller unhealthy",
        "watchdog petting resumed",
    ]
