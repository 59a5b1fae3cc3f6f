"""The OPC UA server's standard address space, read from a file node by node as clients reach it.

asyncua builds the ~6 200 nodes of the standard namespace (Opc.Ua.NodeSet2: types, the Server
object) in memory at every start, ~50 MB resident for the life of the station, generated code
included, while SCADA reads the station's own nodes and a handful of standard ones.  asyncua can
instead take them from a `shelve` file (`Server.init(shelf_file)`), copying a node into memory when
it is first read.  It writes that file itself when it is missing, but from the address space it has
just built in the station, which then keeps all of it; and with Python's own dbm (`dbm.dumb`, on an
interpreter without gdbm) the shelf is ``NAME.dat`` and ``NAME.dir``, so its check for ``NAME``
fails and it builds the address space again at every start.

So the shelf is written by a child process (``python -m edge.fieldbus.opcua_aspace PATH``, ~5 s,
once per asyncua and Python version and shipped companion NodeSets), with the companion models
(DI, IA, Machinery: `edge.fieldbus.opcua_nodesets`) imported into it by asyncua's XML importer, so
a station start neither builds nor imports them, under the state directory beside the server's key: a pickle
is code, so it is read only from where the station keeps its secrets.  ``NAME`` itself is written
last, so a build cut short leaves nothing that would be read.  If the shelf cannot be had, the
server builds the address space in memory, as it always did, and says so in the log.
"""

from __future__ import annotations

import asyncio
import os
import sys
from importlib.metadata import version
from pathlib import Path
from typing import Any

from edge.fieldbus.opcua_nodesets import COMPANIONS, FIRST_INDEX, CompanionError, digest, nodeset_text
from edge.log import get_logger

log = get_logger("fieldbus.opcua")

PREFIX = "standard-address-space"


def shelf_path(directory: Path) -> Path:
    """The shelf for the installed asyncua and Python (each writes its own nodes and pickles)."""
    py = f"{sys.version_info.major}.{sys.version_info.minor}"
    return Path(directory) / f"{PREFIX}-asyncua{version('asyncua')}-py{py}-models{digest()}"


async def standard_address_space(directory: Path) -> Path | None:
    """The shelf to pass to `Server.init`, written first (in a child process) if it is missing;
    None if it cannot be written (the server then builds the nodes in memory)."""
    path = shelf_path(directory)
    if path.is_file():
        return path
    try:
        proc = await asyncio.create_subprocess_exec(
            *(sys.executable, "-m", "edge.fieldbus.opcua_aspace", str(path)),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
        )
        _, err = await proc.communicate()
    except OSError as exc:
        err, proc = str(exc).encode(), None
    if proc is not None and proc.returncode == 0 and path.is_file():
        log.info("opcua_address_space_written", path=str(path))
        return path
    why = err.decode(errors="replace").strip().splitlines()[-1:] or ["no error output"]
    log.warning("opcua_address_space_in_memory", why=f"the shelf {path} was not written: {why[0]}")
    return None


async def _build_with_companions() -> Any:
    """The standard address space with the companion NodeSets imported (asyncua's `AddressSpace`)."""
    from asyncua import Server

    server = Server()
    await server.init()  # the standard nodes, built in this process only
    for companion in COMPANIONS:
        await server.import_xml(xmlstring=nodeset_text(companion))
    names = await server.get_namespace_array()
    want = [c.uri for c in COMPANIONS]
    if names[FIRST_INDEX:] != want:
        raise CompanionError(f"the companions were imported as namespaces {names[FIRST_INDEX:]}, not {want}")
    return server.iserver.aspace


def write_shelf(path: Path) -> None:
    """Build the standard address space and the companions and write them to ``path`` (in the
    child process)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.name}.partial-{os.getpid()}")
    aspace = asyncio.run(_build_with_companions())
    aspace.make_aspace_shelf(partial)
    # gdbm writes ``partial`` itself; dbm.dumb ``partial.dat``, ``.dir`` and ``.bak``.
    for f in sorted(path.parent.glob(f"{partial.name}*"), key=lambda p: p.name == partial.name):
        os.replace(f, path.with_name(path.name + f.name[len(partial.name) :]))
    if not path.exists():
        path.touch()  # what `Server.init` checks for; dbm finds the .dat and .dir beside it
    for old in path.parent.glob(f"{PREFIX}-*"):
        if not old.name.startswith(path.name):
            old.unlink(missing_ok=True)  # another asyncua's or Python's


if __name__ == "__main__":
    write_shelf(Path(sys.argv[1]))
