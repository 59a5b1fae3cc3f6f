"""The OPC UA companion models the station's address space uses, shipped in ``nodesets/``.

DI (OPC 10000-100), IA (OPC 10000-200, which Machinery requires) and Machinery (OPC 40001-1) are
imported with asyncua's XML importer once, into the standard address-space shelf
(`edge.fieldbus.opcua_aspace`), never at a station's start.  Their namespaces sit at fixed indexes
after the server's own (2 DI, 3 IA, 4 Machinery): the shelf's nodes carry those indexes, so a
station registers the URIs again in the same order (`register_companions`) before its own model.
PackML (OPC 30050) is not loaded: its state machine object is not what the station's PackTags
State object is, and its types alone would only cost memory.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

NODESET_DIR = Path(__file__).with_name("nodesets")

#: The first namespace index a companion takes (0 is OPC UA's, 1 the server's own).
FIRST_INDEX = 2


@dataclass(frozen=True)
class Companion:
    """One shipped NodeSet2 file and the namespace it defines."""

    file: str
    uri: str


COMPANIONS: tuple[Companion, ...] = (
    Companion("Opc.Ua.Di.NodeSet2.xml", "http://opcfoundation.org/UA/DI/"),
    Companion("Opc.Ua.IA.NodeSet2.xml", "http://opcfoundation.org/UA/IA/"),
    Companion("Opc.Ua.Machinery.NodeSet2.xml", "http://opcfoundation.org/UA/Machinery/"),
)
DI_URI, IA_URI, MACHINERY_URI = (c.uri for c in COMPANIONS)

# Nodes for design tools only: they have no parent, and asyncua's importer refuses such nodes.
_DESIGN_TOOL_ONLY = re.compile(r'<UA(\w+) [^>]*DesignToolOnly="true"[^>]*>.*?</UA\1>', re.S)


class CompanionError(RuntimeError):
    """A shipped NodeSet cannot be read, or a server's namespaces do not match the shelf's."""


class _Namespaces(Protocol):
    async def get_namespace_array(self) -> list[str]: ...

    async def register_namespace(self, uri: str) -> int: ...


def nodeset_text(companion: Companion, directory: Path = NODESET_DIR) -> str:
    """The NodeSet's XML as the importer takes it (design-tool-only nodes removed)."""
    path = directory / companion.file
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CompanionError(f"OPC UA nodeset {path}: cannot read it ({exc.strerror})") from None
    if f"<Uri>{companion.uri}</Uri>" not in text:
        raise CompanionError(f"OPC UA nodeset {path}: it does not define namespace {companion.uri}")
    return _DESIGN_TOOL_ONLY.sub("", text)


def digest(directory: Path = NODESET_DIR) -> str:
    """A short hash of the shipped files, so a changed file gets a new shelf."""
    h = hashlib.sha256()
    for c in COMPANIONS:
        h.update(c.file.encode())
        try:
            h.update((directory / c.file).read_bytes())
        except OSError as exc:
            raise CompanionError(
                f"OPC UA nodeset {directory / c.file}: cannot read it ({exc.strerror})"
            ) from None
    return h.hexdigest()[:10]


async def register_companions(server: _Namespaces) -> dict[str, int]:
    """Register the companion URIs at the indexes the shelf's nodes use; their index by URI."""
    found = await server.get_namespace_array()
    if len(found) != FIRST_INDEX:
        raise CompanionError(
            f"OPC UA namespaces {found}: the companions must follow the server's own namespace (index 1)"
        )
    indexes: dict[str, int] = {}
    for want, c in enumerate(COMPANIONS, start=FIRST_INDEX):
        got = await server.register_namespace(c.uri)
        if got != want:
            raise CompanionError(f"OPC UA namespace {c.uri} registered at {got}, the shelf has it at {want}")
        indexes[c.uri] = got
    return indexes
