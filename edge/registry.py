"""Back-ends chosen by name: a table of entries, each naming its code as ``"module:attribute"``.

Every hardware room (motion drivers, cameras, pin factories) keeps such a table, so adding a
back-end is its module plus one entry, and the module is imported only when its name is chosen (a
laptop running the simulator never imports lgpio, pymodbus or pyrealsense2).
"""

from __future__ import annotations

import importlib
from typing import Any, Protocol, TypeVar


class Named(Protocol):
    @property
    def name(self) -> str: ...


_N = TypeVar("_N", bound=Named)


def by_name(*entries: _N, what: str) -> dict[str, _N]:
    """The table of ``entries`` keyed by name, in the order given; a name given twice is a bug."""
    table: dict[str, _N] = {}
    for entry in entries:
        if entry.name in table:
            raise ValueError(f"{what} {entry.name!r} is registered twice")
        table[entry.name] = entry
    return table


def load(target: str) -> Any:
    """The attribute ``"module:attribute"`` names, importing the module now (`ImportError` if absent)."""
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)
