"""Returning freed heap to the operating system (a long-running station must not creep)."""

from __future__ import annotations

import functools
import gc
import sys
from typing import Any

from edge.log import get_logger

log = get_logger("controller.heap")


def trim_heap() -> None:
    """Hand freed heap back to the OS after a cycle (glibc only; elsewhere nothing).

    Depth images are allocated and freed on several threads (camera, journal, executor); glibc
    keeps a per-thread arena for each and does not return their free pages by itself, so without
    this the resident size steps up after the first unusual cycle (a re-grab, a homing) and stays
    there.  A soak shows the steps; see docs/benchmarks.md.

    Call it once the cycle's arrays are released: it can only return pages that are free by then,
    and what is freed after it stays with the process until the next trim (in the measurement worker,
    trimming while the bag's views were still referenced kept 40-65 MB resident between bags).
    """
    libc = _libc()
    if libc is None or not sys.platform.startswith("linux"):
        return
    try:
        libc.malloc_trim(0)
    except AttributeError:  # not glibc (e.g. musl): nothing to trim
        return


def freeze_startup_heap() -> None:
    """Move everything alive after start-up out of the garbage collector's reach.

    The station's start-up leaves ~150 k long-lived objects (the OPC UA address space, the config,
    the imported modules).  Every full collection walked them all, holding the event loop for
    60-210 ms on the dev VM (gc.callbacks, 2026-12-21): a Modbus read arriving then waited as long.
    Frozen, they are never scanned again; objects made afterwards are collected as before.  No
    collection first: it would be the very stall avoided (~170 ms, and it found ~90 objects to free).
    """
    gc.freeze()
    log.info("startup_heap_frozen")  # not gc.get_freeze_count(): it walks every frozen object (~20 ms)


@functools.cache
def _libc() -> Any:
    """The C library, looked up once: `ctypes.util.find_library` runs ``ldconfig -p`` every time
    (a process of its own, a few ms), and a trim comes after every bag."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name:
        return None
    try:
        return ctypes.CDLL(name)
    except OSError:
        return None


M_ARENA_MAX = -8  # glibc <malloc.h>
M_MMAP_THRESHOLD = -3
MAPPED_BLOCK_BYTES = 1 << 20  # a 640x480 depth image (1.2 MB) and up


def limit_arenas(count: int = 2) -> bool:
    """Cap glibc's malloc arenas for this process and the workers it spawns (glibc only).

    glibc gives threads their own arenas (up to 8 per core); the station's threads (camera,
    journal, executor) each keep freed depth images in theirs, so resident memory wanders by tens
    of MB with what each arena happens to hold.  Two arenas keep it flat (docs/benchmarks.md, soak).
    Call it first thing, before threads start; the environment variable reaches spawned workers.
    """
    import os

    os.environ.setdefault("MALLOC_ARENA_MAX", str(count))
    libc = _libc()
    if libc is None or not sys.platform.startswith("linux"):
        return False
    try:
        return bool(libc.mallopt(M_ARENA_MAX, count))
    except AttributeError:  # not glibc
        return False


M_TRIM_THRESHOLD = -1  # glibc <malloc.h>


#: Heap the measurement worker maps before a bag's first view, for the bag's stages to reuse (`warm_heap`):
#: about what a bag's stages fault in after a trim (the worker's resident size without a trim after
#: each bag is ~70 MB above its size with one, docs/benchmarks.md).
WARM_HEAP_MB = 64
# Small enough to fill the heap's free holes first: malloc takes the best-fitting free chunk, and
# `trim_heap` unmapped the holes' pages but left them free, so the next bag's arrays land there first
# (16 MB blocks came from the heap's top and warmed nothing the stages then used).
_WARM_BLOCK_BYTES = 128 << 10


def warm_heap(mb: int = WARM_HEAP_MB) -> None:
    """Map ``mb`` MB of heap pages now and free them, for the next allocations to reuse (glibc, with
    `keep_freed_heap`'s thresholds; elsewhere harmless).

    `trim_heap` hands the worker's free heap back after each bag, so the next bag's stages fault every
    page in again: 5-10 k faults in the finish alone, 15-35 ms of kernel time after the last view, when
    the station waits (issue 16).  Warmed before a bag's first view, while the rail moves to its second,
    the heap's free chunks (the trimmed holes first, then its top) are mapped when the stages allocate,
    and stay mapped through the bag (nothing trims them before the bag's end).  The resident size the
    worker reaches during a bag is about the same (its stages needed those pages anyway), and the trim
    after the bag returns them."""
    import numpy as np

    blocks = []
    for _ in range(max(0, mb) * (1 << 20) // _WARM_BLOCK_BYTES):
        block = np.empty(_WARM_BLOCK_BYTES, np.uint8)
        block[::4096] = 0  # one write a page: the kernel maps each one now
        blocks.append(block)
    del blocks  # freed together, mapped: kept (under the trim threshold) for the stages to reuse


def keep_freed_heap(mmap_threshold_mb: int = 32, trim_threshold_mb: int = 128) -> bool:
    """Reuse freed large blocks instead of mapping fresh pages for each (glibc only).

    For the measurement worker, which allocates and frees the same 1-7 MB arrays stage after stage
    (a view's pixels, a fused cloud's columns, their temporaries).  glibc maps every block over its
    mmap threshold (128 kB at first) on its own and unmaps it when freed, so each new array costs a
    page fault per 4 kB page: about 5 000 faults, 10-17 ms of kernel time a capture on the
    development machine.  Below ``mmap_threshold_mb`` (glibc's own ceiling, 32 MB) blocks come from
    the heap and are reused; the heap is only given back past ``trim_threshold_mb`` free at its top
    (above `WARM_HEAP_MB`, so that a warmed heap is not given back at once), or when `trim_heap` runs,
    which the worker does after each bag.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(name)
        return bool(
            libc.mallopt(M_MMAP_THRESHOLD, mmap_threshold_mb << 20)
            and libc.mallopt(M_TRIM_THRESHOLD, trim_threshold_mb << 20)
        )
    except (OSError, AttributeError):  # not glibc
        return False


def map_big_blocks(threshold: int = MAPPED_BLOCK_BYTES) -> bool:
    """Give every block of ``threshold`` bytes and more its own mapping, returned to the OS the
    moment it is freed (this process only; glibc only).

    glibc does that from 128 KiB by default, but raises the threshold to the largest mapped block
    freed so far (up to 32 MiB), so after the first bag the depth images and the simulated camera's
    renders live in the arenas.  `trim_heap` returns an arena's free pages except the free top of a
    thread's arena: with the renders in it, the station's resident size stepped up by 5-30 MB at
    times and stayed (docs/benchmarks.md, issue 16).  A fixed threshold keeps glibc from raising it.
    Not for the measurement worker: its pipeline reuses big blocks, which mapped afresh every time
    would be page-faulted in again and again (twice its time per bag at 256 KiB).
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or not sys.platform.startswith("linux"):
        return False
    try:
        return bool(ctypes.CDLL(name).mallopt(M_MMAP_THRESHOLD, threshold))
    except (OSError, AttributeError):  # not glibc
        return False


def configure_heap() -> None:
    """The station process's heap settings: call it first thing, before threads start."""
    limit_arenas()
    map_big_blocks()
