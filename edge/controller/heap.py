"""Returning freed heap to the operating system (a long-running station must not creep)."""

from __future__ import annotations

import sys


def trim_heap() -> None:
    """Hand freed heap back to the OS after a cycle (glibc only; elsewhere nothing).

    Depth images are allocated and freed on several threads (camera, journal, executor); glibc
    keeps a per-thread arena for each and does not return their free pages by itself, so without
    this the resident size steps up after the first unusual cycle (a re-grab, a homing) and stays
    there.  A soak shows the steps; see docs/benchmarks.md.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError):  # not glibc (e.g. musl): nothing to trim
        return
