"""Each bag's picture, kept in ``state_dir/pictures`` under a size cap with the rotation chosen.

``[cycle] pictures`` (on by default) writes ``bag-00000042.png`` (`edge.vision.snapshot.write_bag_picture`)
after each measurement, in a thread and off the cycle's path: the result is journalled and published
without waiting for it.  Then `to_delete` (pure) picks what goes: beyond ``pictures_keep_last``
(rotation ``count``) or older than ``pictures_max_age_days`` (``age``), and always the oldest beyond
``pictures_max_mb``.  Below the keeping floor (`edge.controller.disk.keeping_floor_mb`:
``pictures_min_free_mb``, at least ``[journal] min_free_mb``) free on the file system nothing is
written, so a nearly full SD card keeps its room for the journal.  Keeping is best effort: a failure is logged
(``picture_not_kept``) and measuring goes on.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from edge.controller.config import CycleSection
from edge.controller.disk import MB, FreeMb, free_mb, keeping_floor_mb
from edge.errors import EdgeError
from edge.log import get_logger
from edge.results import BagResult
from edge.vision.capture import Capture

log = get_logger("station")

PICTURES_DIR = "pictures"


@dataclass(frozen=True)
class KeptPicture:
    """One picture on disk: its name (which sorts by bag), size and modification time."""

    name: str
    size_bytes: int
    mtime_s: float


def to_delete(kept: Sequence[KeptPicture], cycle: CycleSection, now_s: float) -> list[str]:
    """The names to delete, oldest first: the rotation's, then the oldest beyond the size cap."""
    newest_first = sorted(kept, key=lambda k: (k.mtime_s, k.name), reverse=True)
    if cycle.pictures_rotation == "count":
        stay = newest_first[: cycle.pictures_keep_last]
    else:
        oldest_s = now_s - cycle.pictures_max_age_days * 86400.0
        stay = [k for k in newest_first if k.mtime_s >= oldest_s]
    cap, total, capped = cycle.pictures_max_mb * MB, 0, []
    for k in stay:
        total += k.size_bytes
        if total > cap:
            break
        capped.append(k)
    keep = {k.name for k in capped}
    return [k.name for k in reversed(newest_first) if k.name not in keep]


def list_pictures(root: Path) -> list[KeptPicture]:
    """The PNGs under ``root`` (none if it does not exist)."""
    if not root.is_dir():
        return []
    out = []
    for p in root.glob("*.png"):
        try:
            st = p.stat()
        except FileNotFoundError:  # deleted meanwhile
            continue
        out.append(KeptPicture(p.name, st.st_size, st.st_mtime))
    return out


class PictureKeeper:
    """Writes each bag's picture and rotates the directory (`keep` returns at once)."""

    def __init__(
        self,
        cycle: CycleSection,
        root: Path,
        *,
        free_mb: FreeMb = free_mb,
        now: Callable[[], float] = time.time,
        journal_min_free_mb: float = 0.0,
    ) -> None:
        self.cycle, self.root = cycle, root
        self.floor_mb = keeping_floor_mb(cycle, journal_min_free_mb)
        self._free_mb, self._now = free_mb, now
        self._tasks: set[asyncio.Task[None]] = set()
        self._short_of_space = False
        self.kept = 0

    def __repr__(self) -> str:
        return f"<PictureKeeper {self.root} kept={self.kept} pending={len(self._tasks)}>"

    def keep(self, capture: Capture, result: BagResult, name: str, title: str) -> None:
        """Write ``name``.png of this bag in the background (nothing if ``[cycle] pictures`` is off)."""
        if not self.cycle.pictures:
            return
        task = asyncio.ensure_future(self._keep(capture, result, name, title))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def drain(self) -> None:
        """Wait for the pictures under way (tests, and a tidy shutdown)."""
        while self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)

    async def _keep(self, capture: Capture, result: BagResult, name: str, title: str) -> None:
        try:
            written = await asyncio.to_thread(self._write_and_rotate, capture, result, name, title)
        except (OSError, EdgeError, ValueError) as exc:  # best effort: the bag's result is not at stake
            log.warning("picture_not_kept", directory=str(self.root), picture=name, error=str(exc))
            return
        if written:
            self.kept += 1

    def _write_and_rotate(self, capture: Capture, result: BagResult, name: str, title: str) -> bool:
        from edge.vision.snapshot import write_bag_picture

        free = self._free_mb(self.root)
        if free < self.floor_mb:
            if not self._short_of_space:
                log.warning(
                    "pictures_paused",
                    free_mb=round(free, 1),
                    min_free_mb=self.floor_mb,
                    why="the file system is nearly full; pictures resume when it has room",
                )
            self._short_of_space = True
            return False
        if self._short_of_space:
            log.info("pictures_resumed", free_mb=round(free, 1))
            self._short_of_space = False
        self.root.mkdir(parents=True, exist_ok=True)
        write_bag_picture(self.root / f"{name}.png", capture, result, title)
        for gone in to_delete(list_pictures(self.root), self.cycle, self._now()):
            (self.root / gone).unlink(missing_ok=True)
        return True


__all__ = ["MB", "PICTURES_DIR", "KeptPicture", "PictureKeeper", "free_mb", "list_pictures", "to_delete"]
