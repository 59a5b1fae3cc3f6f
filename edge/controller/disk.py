"""The state directory's free space: one measure (`free_mb`) and the two floors read against it.

* ``[journal] min_free_mb`` is the journal's floor.  Below it the station takes no bag: `JournalFloor`
  latches `FaultCode.STATE_DIR_FULL` (the station aborts, the PLC reads the fault code) at start and
  before each bag, and refuses Clear and Reset while it holds, so the journal keeps the room to record
  the refused bag and everything before it.
* The keeping floor (`keeping_floor_mb`): kept captures and pictures are written only while the file
  system keeps at least ``[cycle] pictures_min_free_mb`` free after the write, and never less than the
  journal's floor, so keeping stops (logged) before the journal's floor is reached.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

from edge.controller.config import CycleSection
from edge.faults import FaultCode
from edge.log import get_logger
from edge.safety.interlock import Interlock

log = get_logger("station")

MB = 1024 * 1024

FreeMb = Callable[[Path], float]
"""Free space on a path's file system in MB (`free_mb`; tests pass a scripted one)."""


def free_mb(path: Path) -> float:
    """Free space on ``path``'s file system (its nearest existing parent), for the station's user."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free / MB


def keeping_floor_mb(cycle: CycleSection, journal_min_free_mb: float) -> float:
    """The free space kept captures and pictures must leave: the pictures' floor, at least the journal's."""
    return max(cycle.pictures_min_free_mb, journal_min_free_mb)


def below_floor(free: float, min_free_mb: float, what: Path) -> str | None:
    """Why ``what``'s file system is below the journal's floor, or None when it is not."""
    if free >= min_free_mb:
        return None
    return (
        f"{what}: {free:.1f} MB free, below [journal] min_free_mb {min_free_mb:g} MB; "
        "free space there (old captures, pictures, logs), then Clear"
    )


class JournalFloor:
    """Latches `FaultCode.STATE_DIR_FULL` while the state directory is below ``[journal] min_free_mb``."""

    def __init__(
        self,
        state_dir: Path,
        min_free_mb: float,
        interlock: Interlock,
        now_s: Callable[[], float],
        *,
        free: FreeMb = free_mb,
    ) -> None:
        self.state_dir, self.min_free_mb = state_dir, min_free_mb
        self._interlock, self._now_s, self._free = interlock, now_s, free

    def __repr__(self) -> str:
        return f"<JournalFloor {self.state_dir} min_free_mb={self.min_free_mb:g}>"

    def refusal(self) -> str | None:
        """Why the station must take no bag now (below the floor), or None."""
        try:
            free = self._free(self.state_dir)
        except OSError as exc:  # a state dir that cannot even be measured cannot take a journal write
            return f"{self.state_dir}: cannot read its free space ({exc.strerror or exc})"
        return below_floor(free, self.min_free_mb, self.state_dir)

    def check(self) -> str | None:
        """Latch the fault if below the floor (logged once per latch), and say why; None when above."""
        why = self.refusal()
        if why is None:
            return None
        latched = self._interlock.latched
        if latched is None or latched.code is not FaultCode.STATE_DIR_FULL:
            log.error("journal_floor_crossed", code=int(FaultCode.STATE_DIR_FULL), cause=why)
        self._interlock.latch(FaultCode.STATE_DIR_FULL, why, self._now_s())
        return why


__all__ = ["MB", "FreeMb", "JournalFloor", "below_floor", "free_mb", "keeping_floor_mb"]
