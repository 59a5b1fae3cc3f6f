"""The soak's memory figures: the station process and each of its children, by role.

A station is its shell (this process), its measurement worker (with multiprocessing's resource
tracker) and its OPC UA server's process (`edge.fieldbus.process`); the simulated camera's render
process stands in for hardware and is reported apart.  Each is read two ways:

* **RSS** (``VmRSS``), the figure issue 16's target is stated in.  It counts every page of a shared
  library a process has mapped in full, once per process, and how many it maps depends on the kernel
  (how much of a file it maps at a fault), so the same code reads differently on another kernel.
* **PSS** (``Pss`` in ``smaps_rollup``): each shared page divided among the processes that map it,
  so the station's processes add up to what they take of the board's memory.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from edge.controller.heap import trim_heap

ROLES = ("worker", "opcua", "sim_camera")


@dataclass(frozen=True)
class Mem:
    rss_mb: float = 0.0
    pss_mb: float = 0.0
    peak_rss_mb: float = 0.0  # ``VmHWM``: the most it was resident since it started (summed: a bound)

    def __add__(self, other: Mem) -> Mem:
        return Mem(
            self.rss_mb + other.rss_mb, self.pss_mb + other.pss_mb, self.peak_rss_mb + other.peak_rss_mb
        )


def _kb_field(path: str, name: str) -> float:
    try:
        with open(path, encoding="ascii") as fh:
            for line in fh:
                if line.startswith(name):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return float("nan")


def process_mem(pid: int | None = None) -> Mem:
    """RSS, PSS and peak RSS of ``pid`` (default: this process), MB; NaN where /proc does not say."""
    pid = pid or os.getpid()
    status = f"/proc/{pid}/status"
    return Mem(
        _kb_field(status, "VmRSS:"),
        _kb_field(f"/proc/{pid}/smaps_rollup", "Pss:"),
        _kb_field(status, "VmHWM:"),
    )


def children(pid: int | None = None) -> list[int]:
    """The child processes of ``pid`` (default: this process)."""
    pid = pid or os.getpid()
    try:
        with open(f"/proc/{pid}/task/{pid}/children", encoding="ascii") as fh:
            return [int(p) for p in fh.read().split()]
    except OSError:
        return []


def is_sim_renderer(pid: int) -> bool:
    """The simulated camera's render process: the one child that maps Open3D (the measurement worker
    does not import it).  It stands in for hardware, so its memory is not the station's."""
    try:
        with open(f"/proc/{pid}/maps", encoding="ascii", errors="replace") as fh:
            return "open3d" in fh.read()
    except OSError:
        return False


def role(pid: int) -> str:
    """Which of `ROLES` the station's child ``pid`` plays."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            if b"edge.fieldbus.process_child" in fh.read():
                return "opcua"
    except OSError:
        pass
    return "sim_camera" if is_sim_renderer(pid) else "worker"


def children_mem(parent: int | None = None) -> dict[str, Mem]:
    """The station's children's memory, summed by role (every role present, zero when absent);
    ``parent``: the station's pid, when it is not this process."""
    out = dict.fromkeys(ROLES, Mem())
    for pid in children(parent):
        r = role(pid)
        out[r] = out[r] + process_mem(pid)
    return out


class MemorySampler:
    """The station's memory during a soak: after bag 1, after the warm-up, at the end, and every
    tenth of the run.  Sampled after the heap trim the station performs after every cycle anyway,
    not before it."""

    def __init__(self, bags: int) -> None:
        self.bags = bags
        self.warm = min(20, max(1, bags // 10))
        self.every = max(1, bags // 10)
        self.at: dict[str, dict[str, Mem]] = {}  # "first", "warm", "end": main and each role
        self.checkpoints: list[tuple[float, ...]] = []

    def sample(self, n: int) -> None:
        trim_heap()
        keys = [k for k, at in (("first", 1), ("warm", self.warm), ("end", self.bags)) if n == at]
        if not keys and not (n % self.every == 0 or n == self.bags):
            return
        now = {"main": process_mem(), **children_mem()}
        for key in keys:
            self.at[key] = now
        if n % self.every == 0 or n == self.bags:
            self.checkpoints.append((n, *(round(now[k].rss_mb, 1) for k in ("main", *ROLES))))

    def _get(self, key: str, who: str) -> Mem:
        return self.at.get(key, {}).get(who, Mem(float("nan"), float("nan")))

    @property
    def growth_mb(self) -> float:
        return self._get("end", "main").rss_mb - self._get("warm", "main").rss_mb

    def figures(self) -> dict[str, Any]:
        end = {who: self._get("end", who) for who in ("main", *ROLES)}
        station = end["main"] + end["worker"] + end["opcua"]

        def mb(v: float) -> float:
            return round(v, 1)

        return {
            "rss_mb_after_first_bag": mb(self._get("first", "main").rss_mb),
            f"rss_mb_after_{self.warm}_bags": mb(self._get("warm", "main").rss_mb),
            "rss_mb_end": mb(end["main"].rss_mb),
            "rss_growth_mb_after_warmup": mb(self.growth_mb),
            "worker_rss_mb_warm": mb(self._get("warm", "worker").rss_mb),
            "worker_rss_mb_end": mb(end["worker"].rss_mb),
            # Its most resident, in a bag's stages (the heap warmed for them, `warm_heap`) or at start.
            "worker_peak_rss_mb": mb(end["worker"].peak_rss_mb),
            "opcua_rss_mb_end": mb(end["opcua"].rss_mb),
            # The station's processes: its shell, its measurement worker and its OPC UA server.
            "station_and_worker_rss_mb_end": mb(station.rss_mb),
            "station_and_worker_pss_mb_end": mb(station.pss_mb),
            "pss_mb_end_main_worker_opcua": [mb(end[k].pss_mb) for k in ("main", "worker", "opcua")],
            "sim_camera_rss_mb_end": mb(end["sim_camera"].rss_mb),
            "rss_checkpoints_bag_main_worker_opcua_sim_camera_mb": self.checkpoints,
        }
