"""The standard address space from a shelf written once by a child process: the server reads its
nodes as they are asked for instead of building all ~6 200 in memory (~50 MB, issue 16)."""

from __future__ import annotations

import asyncio
import socket
import sys
from pathlib import Path

import pytest
import structlog
from asyncua import Client, Server, ua

from edge.fieldbus.config import OpcUaSection
from edge.fieldbus.opcua_aspace import PREFIX, shelf_path, standard_address_space
from edge.fieldbus.opcua_server import OpcUaServer

# The product's own shelf path, from an empty state dir: no prebuilt shelf (tests/conftest.py).
pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120), pytest.mark.cold_shelf]


@pytest.fixture(scope="module")
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture(scope="module")
async def shelf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = await standard_address_space(tmp_path_factory.mktemp("opcua"))
    assert path is not None and path == shelf_path(path.parent)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_the_shelf_is_written_once(shelf: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    async def no_child(*args: object, **kw: object) -> None:
        raise AssertionError("the shelf was written again")

    monkeypatch.setattr(asyncio, "create_subprocess_exec", no_child)
    assert await standard_address_space(shelf.parent) == shelf
    assert not list(shelf.parent.glob("*.partial-*")), "the child's partial files were renamed"


async def test_a_server_on_the_shelf_reads_standard_nodes_without_building_them(shelf: Path) -> None:
    server = Server()
    await server.init(shelf)
    try:
        types = server.get_node(ua.NodeId(ua.ObjectIds.BaseDataType))
        assert (await types.read_browse_name()).Name == "BaseDataType"
        children = {(await n.read_browse_name()).Name for n in await types.get_children()}
        assert {"Number", "String", "Boolean", "Structure"} <= children
        namespaces = await server.get_node(ua.NodeId(ua.ObjectIds.Server_NamespaceArray)).read_value()
        assert namespaces[0] == "http://opcfoundation.org/UA/"
        assert len(server.iserver.aspace._nodes) < 200, "the standard address space was built in memory"
    finally:
        await server.stop()


async def test_the_station_server_starts_on_the_shelf_and_answers(tmp_path: Path) -> None:
    cfg = OpcUaSection(port=_free_port(), allow_none_policy=True, anonymous="read")
    server = OpcUaServer(cfg, "edge-test", tmp_path)
    await server.start(lambda event: None)
    try:
        assert shelf_path(tmp_path / "opcua").is_file()
        async with Client(server.endpoint_url, timeout=5) as c:
            state = c.get_node(ua.NodeId(ua.ObjectIds.Server_ServerStatus_State))
            assert await state.read_value() == ua.ServerState.Running
        assert server._server is not None and len(server._server.iserver.aspace._nodes) < 1000
    finally:
        await server.aclose()


async def test_without_a_shelf_the_nodes_are_built_in_memory_as_before(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sys, "executable", "/bin/false")  # the child fails
    with structlog.testing.capture_logs() as logs:
        assert await standard_address_space(tmp_path) is None
    assert [e["event"] for e in logs] == ["opcua_address_space_in_memory"]
    assert not list(tmp_path.iterdir()), "a failed build leaves nothing that would be read"


def test_a_new_shelf_replaces_another_versions(tmp_path: Path) -> None:
    from edge.fieldbus.opcua_aspace import write_shelf

    old = tmp_path / f"{PREFIX}-asyncua0.9-py3.9"
    for suffix in ("", ".dat", ".dir", ".bak"):
        old.with_name(old.name + suffix).write_bytes(b"")
    write_shelf(shelf_path(tmp_path))
    names = {p.name for p in tmp_path.iterdir()}
    assert shelf_path(tmp_path).name in names
    assert not any(n.startswith(old.name) for n in names)


async def test_the_shelf_holds_the_companion_models(shelf: Path) -> None:
    from edge.fieldbus.opcua_nodesets import register_companions

    server = Server()
    await server.init(shelf)
    try:
        await register_companions(server)
        machines = server.get_node(ua.NodeId(1001, 4))  # Machinery's Objects/Machines
        assert (await machines.read_browse_name()).Name == "Machines"
        di_type = server.get_node(ua.NodeId(1002, 2))  # DI's DeviceType
        assert (await di_type.read_browse_name()).Name == "DeviceType"
        assert len(server.iserver.aspace._nodes) < 300, "the companions were built in memory"
    finally:
        await server.stop()


async def test_without_a_shelf_the_station_imports_the_companions_itself(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import edge.fieldbus.opcua_server as mod

    async def no_shelf(directory: Path) -> None:
        return None

    monkeypatch.setattr(mod, "standard_address_space", no_shelf)
    cfg = OpcUaSection(port=_free_port(), allow_none_policy=True, anonymous="read")
    server = OpcUaServer(cfg, "edge-test", tmp_path)
    await server.start(lambda event: None)
    try:
        async with Client(server.endpoint_url, timeout=5) as c:
            ns = await c.get_namespace_index("urn:edge-bagdim:dimensioner:model")
            length = c.get_node(ua.NodeId("Measurement.Length", ns))
            assert (await length.read_browse_name()).Name == "Length"
    finally:
        await server.aclose()
