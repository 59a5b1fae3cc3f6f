"""The shipped companion NodeSets: read as the importer takes them, registered where the shelf has them."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from edge.fieldbus.opcua_nodesets import (
    COMPANIONS,
    FIRST_INDEX,
    NODESET_DIR,
    CompanionError,
    digest,
    nodeset_text,
    register_companions,
)

pytestmark = pytest.mark.anyio


def test_the_shipped_files_are_there_small_and_licensed() -> None:
    for c in COMPANIONS:
        path = NODESET_DIR / c.file
        assert path.stat().st_size < 2_000_000, f"{c.file} is over 2 MB"
        assert "OPC Foundation MIT License" in path.read_text(encoding="utf-8")[:3000]
    assert (NODESET_DIR / "LICENSE.OPC-Foundation").is_file()


def test_design_tool_only_nodes_are_dropped_and_the_rest_kept() -> None:
    di = COMPANIONS[0]
    raw = (NODESET_DIR / di.file).read_text(encoding="utf-8")
    text = nodeset_text(di)
    assert 'DesignToolOnly="true"' in raw and 'DesignToolOnly="true"' not in text
    assert text.count("<UAObjectType ") == raw.count("<UAObjectType ")


def test_a_missing_or_foreign_nodeset_is_refused_by_name(tmp_path: Path) -> None:
    machinery = COMPANIONS[2]
    with pytest.raises(
        CompanionError, match=rf"nodeset {tmp_path}/Opc.Ua.Machinery.NodeSet2.xml: cannot read it"
    ):
        nodeset_text(machinery, tmp_path)
    shutil.copy(
        NODESET_DIR / COMPANIONS[0].file, tmp_path / machinery.file
    )  # DI's file under Machinery's name
    with pytest.raises(
        CompanionError, match=re.escape("it does not define namespace http://opcfoundation.org/UA/Machinery/")
    ):
        nodeset_text(machinery, tmp_path)
    with pytest.raises(CompanionError, match="cannot read it"):
        digest(tmp_path / "absent")


def test_the_digest_changes_with_a_file(tmp_path: Path) -> None:
    for c in COMPANIONS:
        shutil.copy(NODESET_DIR / c.file, tmp_path / c.file)
    assert digest(tmp_path) == digest()
    (tmp_path / COMPANIONS[1].file).write_text("changed", encoding="utf-8")
    assert digest(tmp_path) != digest()


class FakeNamespaces:
    def __init__(self, names: list[str]) -> None:
        self.names = names

    async def get_namespace_array(self) -> list[str]:
        return list(self.names)

    async def register_namespace(self, uri: str) -> int:
        self.names.append(uri)
        return len(self.names) - 1


async def test_companions_are_registered_at_the_shelfs_indexes() -> None:
    server = FakeNamespaces(["http://opcfoundation.org/UA/", "urn:edge:s1"])
    got = await register_companions(server)
    assert got == {c.uri: i for i, c in enumerate(COMPANIONS, start=FIRST_INDEX)}


async def test_a_namespace_registered_before_them_is_refused() -> None:
    server = FakeNamespaces(["http://opcfoundation.org/UA/", "urn:edge:s1", "urn:other"])
    with pytest.raises(
        CompanionError, match=r"the companions must follow the server's own namespace \(index 1\)"
    ):
        await register_companions(server)


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"
