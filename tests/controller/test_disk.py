"""A full disk (issue 18, item 1): keeping captures and pictures is best effort and stops before the
journal's floor; below ``[journal] min_free_mb`` the station refuses bags with fault 301, loses
nothing already recorded, and a Clear recovers once there is room again.

Free space is scripted here (`Station(free=...)`, `Room(free=...)`); `test_a_real_full_tmpfs...`
fills a real 4 MB tmpfs and skips when this process may not mount one.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from edge.config import StationConfig
from edge.controller.config import CycleSection, JournalSection
from edge.controller.disk import JournalFloor, below_floor, keeping_floor_mb
from edge.controller.pictures import PictureKeeper
from edge.controller.views import Room, capture_size_mb, keep_capture
from edge.faults import FaultCode
from edge.fieldbus.base import BagArrived, ResultAcknowledged
from edge.packml import Command, State
from edge.results import BagResult, ReasonCode, ResultStatus
from edge.safety.interlock import Interlock
from edge.vision.capture import Capture, CaptureFrame, Intrinsics
from tests.controller.test_station import Rigged, _cfg, _to_execute, rigged_station

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(180)]

MB = 1024 * 1024


@contextlib.asynccontextmanager
async def _station(cfg: StationConfig, free: list[float] | None) -> AsyncIterator[Rigged]:
    """The test_station rig, with the state dir's free space scripted (``free[0]`` MB) or real (None)."""
    extra: dict[str, Any] = {} if free is None else {"free": lambda _path: free[0]}
    async with rigged_station(cfg, **extra) as r:
        yield r


async def _one_bag(r: Rigged) -> Any:
    n = len(r.bus.results)
    r.bus.inject(BagArrived("plc"))
    await r.until("published a result", lambda: len(r.bus.results) == n + 1)
    shown = r.bus.results[-1]
    r.bus.inject(ResultAcknowledged(shown.sequence, "plc"))
    await r.until("acknowledged", lambda: r.station.publisher.pending == 0 and not r.station.sequencer.busy)
    return shown


async def test_below_the_floor_a_bag_is_refused_with_fault_301_nothing_is_lost_and_clear_recovers(
    tmp_path: Path,
) -> None:
    free = [5000.0]
    async with _station(_cfg(tmp_path), free) as r:
        st = r.station
        await _to_execute(r)
        first = await _one_bag(r)
        assert first.status is ResultStatus.OK

        free[0] = 10.0  # below [journal] min_free_mb (64 by default)
        with capture_logs() as logs:
            refused = await _one_bag(r)
        assert refused.status is ResultStatus.FAILED and refused.reason is ReasonCode.INTERLOCK
        assert st.cycle.last_result is not None
        assert "fault 301" in st.cycle.last_result.message
        assert "10.0 MB free, below [journal] min_free_mb 64 MB" in st.cycle.last_result.message
        crossed = [e for e in logs if e["event"] == "journal_floor_crossed"]
        assert len(crossed) == 1 and crossed[0]["code"] == 301
        await r.until_state(State.ABORTED)
        await r.until(
            "fault 301 on the buses", lambda: r.bus.status is not None and r.bus.status.fault_code == 301
        )
        fault = st.status()["fault"]
        assert fault["code"] == 301 and fault["name"] == "STATE_DIR_FULL"
        assert fault["cause"].startswith(f"{st.cfg.station.state_dir}: 10.0 MB free")

        rows = sorted(st.journal.db.history(), key=lambda row: row.sequence)
        assert [(row.sequence, row.final, row.acked, row.status) for row in rows] == [
            (1, True, True, "ok"),
            (2, True, True, "failed"),
        ]

        with capture_logs() as logs:
            r.send(Command.CLEAR)  # refused while the disk is still below the floor
            await r.clock.sleep(1.0)
            await r.until("back in Aborted", lambda: st.machine.state is State.ABORTED)
        refusals = [e["reason"] for e in logs if e["event"] == "clear_refused"]
        assert refusals and refusals[0].startswith("clear refused: ") and "min_free_mb 64 MB" in refusals[0]
        assert st.supervisor.interlock.latched is not None

        free[0] = 500.0  # room again: Clear, Reset, Start, and bags are measured
        r.send(Command.CLEAR)
        await r.until_state(State.STOPPED)
        await _to_execute(r)
        assert r.bus.status is not None and r.bus.status.fault_code == 0
        assert (await _one_bag(r)).status is ResultStatus.OK
        assert [row.sequence for row in st.journal.db.history()] == [1, 2, 3]


async def test_a_station_started_below_the_floor_latches_fault_301_and_refuses_reset(tmp_path: Path) -> None:
    free = [1.0]
    async with _station(_cfg(tmp_path), free) as r:
        st = r.station
        latched = st.supervisor.interlock.latched
        assert latched is not None and latched.code is FaultCode.STATE_DIR_FULL
        r.send(Command.RESET)  # refused: the station aborts and stays there while the disk is full
        await r.until_state(State.ABORTED)
        assert not st.rig.homed
        free[0] = 100.0
        r.send(Command.CLEAR)
        await r.until_state(State.STOPPED)
        await _to_execute(r)
        assert (await _one_bag(r)).status is ResultStatus.OK


def test_the_floor_refusal_names_the_directory_the_free_space_and_the_key(tmp_path: Path) -> None:
    assert below_floor(64.0, 64.0, tmp_path) is None
    assert below_floor(63.96, 64.0, tmp_path) == (
        f"{tmp_path}: 64.0 MB free, below [journal] min_free_mb 64 MB; "
        "free space there (old captures, pictures, logs), then Clear"
    )
    interlock = Interlock()

    def unreadable(_path: Path) -> float:
        raise PermissionError(13, "Permission denied")

    floor = JournalFloor(tmp_path, 64.0, interlock, lambda: 7.0, free=unreadable)
    assert floor.check() == f"{tmp_path}: cannot read its free space (Permission denied)"
    assert interlock.latched is not None and interlock.latched.code is FaultCode.STATE_DIR_FULL
    assert (
        JournalFloor(tmp_path, 0.0, Interlock(), lambda: 0.0, free=lambda _p: 0.0).check() is None
    )  # 0: off


def test_the_journal_floor_default_suits_an_sd_card_and_is_named_when_bad() -> None:
    assert JournalSection().min_free_mb == 64.0
    with pytest.raises(ValueError, match="greater than or equal to 0") as err:
        JournalSection(min_free_mb=-1)
    assert "min_free_mb" in str(err.value)
    with pytest.raises(ValueError, match="valid number") as err:
        StationConfig.model_validate({"journal": {"min_free_mb": "lots"}})
    assert "journal.min_free_mb" in str(err.value)


def test_keeping_stops_at_the_pictures_floor_and_never_below_the_journals() -> None:
    assert keeping_floor_mb(CycleSection(), 64.0) == 1024.0
    assert keeping_floor_mb(CycleSection(pictures_min_free_mb=0), 64.0) == 64.0


def _capture(n: int, px: int = 64) -> Capture:
    rng = np.random.default_rng(n)
    frames = [
        CaptureFrame(a, rng.uniform(0.5, 1.0, (px, px)).astype(np.float32), np.eye(4), name=f"depth_{a}.png")
        for a in (-60, 0, 60)
    ]
    intr = Intrinsics(width=px, height=px, fx=100.0, fy=100.0, cx=px / 2, cy=px / 2)
    return Capture(intrinsics=intr, frames=frames, path=Path(f"bag-{n:08d}"))


def _tree_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


async def test_the_default_20_rejected_captures_stop_before_the_floor(tmp_path: Path) -> None:
    """keep_rejected_captures = 20 on a card with room for a few: keeping stops, logged, above the floor."""
    root, floor_mb = tmp_path / "captures-rejected", 64.0
    size_mb = capture_size_mb(_capture(0, 256), previews=True)
    start_mb = floor_mb + 3.5 * size_mb  # room for three captures above the floor

    def free(_path: Path) -> float:
        return start_mb - _tree_bytes(tmp_path) / MB

    keep = CycleSection().keep_rejected_captures
    assert keep == 20
    with capture_logs() as logs:
        for n in range(1, keep + 1):
            await keep_capture(_capture(n, 256), root, keep, previews=True, room=Room(floor_mb, free))
    kept = sorted(p.name for p in root.iterdir())
    not_kept = [e for e in logs if e["event"] == "capture_not_kept"]
    assert 3 <= len(kept) < keep and len(kept) + len(not_kept) == keep
    assert kept == [f"bag-{n:08d}" for n in range(1, len(kept) + 1)], "the first ones, until the floor"
    assert free(root) >= floor_mb
    first_refused = len(kept) + 1
    assert not_kept[0]["path"] == str(root / f"bag-{first_refused:08d}")
    assert not_kept[0]["reason"].startswith("the file system is nearly full: ")
    assert "keeping stops 64 MB above empty" in not_kept[0]["reason"]


async def test_a_capture_write_that_fails_is_logged_with_its_path_and_leaves_nothing(tmp_path: Path) -> None:
    root = tmp_path / "captures"
    trap = root / "bag-00000007" / "depth_-60.png"
    trap.mkdir(parents=True)  # cv2 cannot write over a directory: write_capture raises CaptureError
    with capture_logs() as logs:
        await keep_capture(_capture(7), root, 5)
    (event,) = [e for e in logs if e["event"] == "capture_not_kept"]
    assert event["path"] == str(root / "bag-00000007")
    assert event["reason"] == f"{trap}: could not write depth image"
    assert not (root / "bag-00000007").exists(), "the capture written part-way is removed"


async def test_pictures_pause_above_the_journal_floor_even_with_their_own_floor_off(tmp_path: Path) -> None:
    keeper = PictureKeeper(
        CycleSection(pictures_min_free_mb=0),
        tmp_path / "pictures",
        free_mb=lambda _p: 50.0,
        journal_min_free_mb=64.0,
    )
    result = BagResult(
        status=ResultStatus.OK, reason=ReasonCode.NONE, length_mm=1.0, width_mm=1.0, height_mm=1.0
    )
    with capture_logs() as logs:
        keeper.keep(_capture(1), result, "bag-00000001", "bag 1")
        await keeper.drain()
    assert keeper.kept == 0 and not (tmp_path / "pictures").exists()
    assert [(e["event"], e["min_free_mb"]) for e in logs if e["event"] == "pictures_paused"] == [
        ("pictures_paused", 64.0)
    ]


# -- a real full file system ------------------------------------------------------------------------


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 4 MB tmpfs (needs root and mount permission: skipped otherwise, saying so)."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root; the scripted-free-space tests cover the logic")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip() or done.returncode}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


async def test_a_real_full_tmpfs_stops_keeping_then_refuses_bags_and_recovers(
    tmp_path: Path, tmpfs: Path
) -> None:
    cfg = _cfg(tmp_path).model_copy(deep=True)
    cfg = StationConfig.model_validate(
        {
            **cfg.model_dump(mode="json"),
            "station": {"state_dir": str(tmpfs / "state")},
            "journal": {"min_free_mb": 1.0},
            "cycle": {"measure_worker": "thread", "keep_captures": 1000, "pictures_min_free_mb": 0},
        }
    )
    async with _station(cfg, None) as r:
        st = r.station
        await _to_execute(r)
        with capture_logs() as logs:
            for _ in range(8):
                assert (await _one_bag(r)).status is ResultStatus.OK
        assert any(e["event"] == "capture_not_kept" for e in logs), "keeping stopped on the full tmpfs"
        assert os.statvfs(tmpfs).f_bavail * os.statvfs(tmpfs).f_frsize >= 1 * MB

        filler = tmpfs / "filler"
        with contextlib.suppress(OSError), filler.open("wb") as f:
            while True:  # the disk fills for another reason (a log, a copy)
                f.write(b"\0" * 65536)
                f.flush()
        filler.write_bytes(filler.read_bytes()[: -MB // 2])  # a little room: the journal can still write
        refused = await _one_bag(r)
        assert refused.status is ResultStatus.FAILED and refused.reason is ReasonCode.INTERLOCK
        await r.until_state(State.ABORTED)
        assert st.status()["fault"]["code"] == 301
        filler.unlink()
        r.send(Command.CLEAR)
        await r.until_state(State.STOPPED)
        await _to_execute(r)
        assert (await _one_bag(r)).status is ResultStatus.OK
        rows = sorted(st.journal.db.history(), key=lambda row: row.sequence)
        assert [row.sequence for row in rows] == list(range(1, 11))
        assert [row.status for row in rows].count("failed") == 1


async def test_virtual_time_stands_still_while_a_kept_capture_is_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # On the simulated station the cycle awaits the captures' writes (a thread) with the virtual
    # clock held, as it holds it for the measurement and the journal: the PLC's scan and a wait in
    # virtual seconds do not run on during the disk's real milliseconds.
    import time

    from edge.controller import views

    cfg = StationConfig.model_validate(
        {**_cfg(tmp_path).model_dump(mode="json"), "cycle": {"measure_worker": "thread", "keep_captures": 5}}
    )
    seen: list[tuple[float, float]] = []
    write = views._write_and_prune

    async with _station(cfg, None) as r:

        def slow_write(*args: Any) -> str | None:
            before = r.clock.now()
            time.sleep(0.3)  # a slow card
            why = write(*args)
            seen.append((before, r.clock.now()))
            return why

        monkeypatch.setattr(views, "_write_and_prune", slow_write)
        await _to_execute(r)
        assert (await _one_bag(r)).status is ResultStatus.OK
    assert len(seen) == 1, "one capture kept"
    (before, after) = seen[0]
    assert after == before, f"virtual time ran {after - before:.1f} s during the write"
    assert (tmp_path / "state" / "captures").is_dir()
