"""The heap settings (`edge.controller.heap`): the station returns big freed blocks to the OS at once;
the measurement worker reuses them instead of faulting in fresh pages."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

_FREED_BLOCK = """
import sys, threading
import numpy as np
from edge.controller.heap import map_big_blocks

def rss():
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:")) / 1024

if sys.argv[1] == "mapped":
    assert map_big_blocks()

def bag():
    first = np.ones((4000, 1000))  # 32 MB, mapped; freeing it raises glibc's threshold to its size
    del first
    second = np.ones((2000, 1000))  # 16 MB: its own mapping, or the thread's arena, which keeps it
    before = rss()
    del second
    return before - rss()

out = []
t = threading.Thread(target=lambda: out.append(bag()))
t.start()
t.join()
print(round(out[0], 1))
"""


GLIBC = Path("/proc/self/status").exists() and sys.platform.startswith("linux")


@pytest.mark.skipif(not GLIBC, reason="glibc on Linux")
@pytest.mark.parametrize(("mode", "returned"), [("mapped", True), ("glibc default", False)])
def test_a_freed_depth_image_sized_block_goes_back_to_the_os(mode: str, returned: bool) -> None:
    out = subprocess.run(
        [sys.executable, "-c", _FREED_BLOCK, mode], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr[-2000:]
    released_mb = float(out.stdout.split()[-1])
    assert (released_mb > 12.0) is returned, f"{mode}: {released_mb} MB returned on free"


PROBE = """
import resource, sys
import numpy as np
from edge.controller.heap import keep_freed_heap, trim_heap
if sys.argv[1] == "keep":
    assert keep_freed_heap()
x = np.random.default_rng(0).normal(size=300_000)  # a view's pixels, 2.4 MB


def stage():  # as a pipeline stage does: temporaries of a few MB alive at once, then freed
    a = x * 2.0
    b = a + x
    c = np.abs(b)
    d = np.stack([a, b, c], axis=1)
    e = d * 3.0
    del a, b, c, d, e


stage()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    stage()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
trim_heap()
"""


@pytest.mark.skipif(not GLIBC, reason="glibc on Linux")
def test_kept_heap_reuses_freed_blocks_where_the_default_faults_in_fresh_pages() -> None:
    def faults(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
        return int(out.stdout.strip())

    default, kept = faults("default"), faults("keep")
    assert kept < 200  # the same heap reused
    assert default > 20 * 1000  # ~2 700 pages a round, faulted in afresh


WARM_PROBE = """
import resource, sys
import numpy as np
from edge.controller.heap import keep_freed_heap, trim_heap, warm_heap
assert keep_freed_heap()
rng = np.random.default_rng(0)


def bag():  # a bag's stages: arrays of many sizes alive together, then all freed
    kept = [np.ones(int(n), np.float32) for n in rng.integers(20_000, 400_000, size=60)]
    del kept


def faults_in_a_bag(warm):
    trim_heap()  # as the worker does after each bag: the free heap's pages go back
    if warm:
        warm_heap()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    bag()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


bag()
print(*(faults_in_a_bag(sys.argv[1] == "warm") for _ in range(3)))
"""


@pytest.mark.skipif(not GLIBC, reason="glibc on Linux")
def test_a_warmed_heap_spares_the_next_bag_the_faults_a_trim_leaves() -> None:
    def faults(mode: str) -> list[int]:
        out = subprocess.run(
            [sys.executable, "-c", WARM_PROBE, mode], capture_output=True, text=True, check=True
        )
        return [int(x) for x in out.stdout.split()]

    cold, warm = faults("cold"), faults("warm")
    assert min(cold) > 5_000  # ~50 MB of arrays a bag, their pages faulted in after each trim
    assert max(warm) < min(cold) / 10  # the trimmed holes and the heap's top were mapped beforehand
