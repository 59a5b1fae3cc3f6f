"""Shared pieces of the OPC UA tests: a free port, a running server, the station object from a client."""

from __future__ import annotations

import socket
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path

from asyncua import Client, ua

from edge.fieldbus.base import FieldbusEvent
from edge.fieldbus.config import OpcUaSection, OpcUaUser
from edge.fieldbus.opcua_model import MODEL_URI, ROOT
from edge.fieldbus.opcua_nodesets import MACHINERY_URI
from edge.fieldbus.opcua_server import OpcUaServer
from edge.fieldbus.passwords import hash_password

STATION = "edge-test"
# Cheap scrypt parameters keep the tests fast; the format and the check are the production ones.
USERS = [
    OpcUaUser(name="viewer", password_hash=hash_password("view-pw", n=2**10), role="viewer"),
    OpcUaUser(name="op", password_hash=hash_password("op-pw", n=2**10), role="operator"),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@asynccontextmanager
async def running_server(
    state_dir: Path,
    journal: Path | None = None,
    sink: Callable[[FieldbusEvent], None] | None = None,
    *,
    sim_auto_trust: bool = False,
) -> AsyncIterator[OpcUaServer]:
    cfg = OpcUaSection(
        port=free_port(),
        allow_none_policy=True,
        anonymous="read",
        users=USERS,
        auto_trust_clients=sim_auto_trust,
    )
    server = OpcUaServer(cfg, STATION, state_dir, journal_path=journal, sim=sim_auto_trust)
    await server.start(sink or (lambda e: None))
    try:
        yield server
    finally:
        await server.aclose()


def client(url: str, user: str | None = None, password: str | None = None) -> Client:
    c = Client(url, timeout=5)
    if user:
        c.set_user(user)
        c.set_password(password or "")
    return c


async def station(c: Client) -> tuple[int, ua.Node]:
    """The model namespace's index and the station object, found by its browse path."""
    ns = await c.get_namespace_index(MODEL_URI)
    machinery = await c.get_namespace_index(MACHINERY_URI)
    return ns, await c.nodes.objects.get_child([f"{machinery}:Machines", f"{ns}:{ROOT}"])
