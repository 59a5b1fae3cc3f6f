"""Each bag's picture: written off the cycle's path, rotated by count or age, capped in size, paused
on a nearly full disk, and never an error for the bag; kept depth PNGs get a colour companion."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from structlog.testing import capture_logs

from edge.controller.config import CycleSection
from edge.controller.pictures import MB, KeptPicture, PictureKeeper, list_pictures, to_delete
from edge.controller.views import keep_capture
from edge.results import BagResult, ReasonCode, ResultStatus
from edge.vision.capture import Capture, CaptureFrame, Intrinsics, read_capture

INTR = Intrinsics(width=64, height=48, fx=40.0, fy=40.0, cx=31.5, cy=23.5)
OK = BagResult(ResultStatus.OK, length_mm=412.3, width_mm=300.1, height_mm=120.0, volume_l=12.5)
REJECTED = BagResult(ResultStatus.REJECTED, ReasonCode.NO_BAG, "no view shows a bag")


def _capture(name: str = "bag-00000001") -> Capture:
    depth = np.linspace(0.3, 1.5, INTR.width * INTR.height, dtype=np.float32).reshape(INTR.height, -1)
    depth[:5] = 0.0  # no data: black in the pictures
    frames = [CaptureFrame(angle_deg=a, depth_m=depth.copy()) for a in (-60.0, 0.0, 60.0)]
    return Capture(INTR, frames, path=Path(name))


def _cycle(**kw: object) -> CycleSection:
    return CycleSection.model_validate(kw)


def _kept(n: int, size_mb: float = 1.0, step_s: float = 86400.0) -> list[KeptPicture]:
    return [KeptPicture(f"bag-{i:08d}.png", int(size_mb * MB), 1000.0 + i * step_s) for i in range(1, n + 1)]


def test_count_rotation_keeps_the_last_n_and_deletes_oldest_first() -> None:
    gone = to_delete(_kept(5), _cycle(pictures_keep_last=3), now_s=0.0)
    assert gone == ["bag-00000001.png", "bag-00000002.png"]


def test_age_rotation_keeps_what_is_younger_than_the_limit() -> None:
    kept = _kept(5)  # a day apart: the newest at 1000 + 5 days
    now = kept[-1].mtime_s + 0.5 * 86400.0
    gone = to_delete(kept, _cycle(pictures_rotation="age", pictures_max_age_days=2), now_s=now)
    assert gone == ["bag-00000001.png", "bag-00000002.png", "bag-00000003.png"]


def test_the_size_cap_wins_over_either_rotation() -> None:
    for rotation in ("count", "age"):
        cycle = _cycle(pictures_rotation=rotation, pictures_max_mb=2.5, pictures_max_age_days=3650)
        gone = to_delete(_kept(5), cycle, now_s=1000.0 + 6 * 86400.0)
        assert gone == ["bag-00000001.png", "bag-00000002.png", "bag-00000003.png"], rotation


def test_the_defaults_are_on_and_capped_for_an_sd_card() -> None:
    c = CycleSection()
    assert c.pictures and c.depth_previews and c.pictures_rotation == "count"
    assert c.pictures_max_mb <= 100 and c.pictures_min_free_mb >= 1024


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("pictures_rotation", "size", "Input should be 'count' or 'age'"),
        ("pictures_max_mb", 0, "greater than 0"),
        ("pictures_keep_last", 0, "greater than or equal to 1"),
    ],
)
def test_bad_picture_settings_are_named(key: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message) as err:
        _cycle(**{key: value})
    assert key in str(err.value)


def test_the_keeper_writes_each_bag_and_rotates(tmp_path: Path) -> None:
    async def scenario() -> PictureKeeper:
        keeper = PictureKeeper(_cycle(pictures_keep_last=2), tmp_path / "pictures", free_mb=lambda _: 1e6)
        for n, result in enumerate((OK, REJECTED, OK), start=1):
            keeper.keep(_capture(f"bag-{n:08d}"), result, f"bag-{n:08d}", f"bag {n}")
            await keeper.drain()
            os.utime(tmp_path / "pictures" / f"bag-{n:08d}.png", (1000.0 + n, 1000.0 + n))
        return keeper

    keeper = asyncio.run(scenario())
    assert sorted(p.name for p in list_pictures(tmp_path / "pictures")) == [
        "bag-00000002.png",
        "bag-00000003.png",
    ]
    assert keeper.kept == 3
    img = cv2.imread(str(tmp_path / "pictures" / "bag-00000003.png"))
    assert img.shape == (300 + 64, 3 * 400, 3)  # three views and the result strip
    assert img[300:].std() > 0 and img[:300].std() > 0


def test_a_nearly_full_disk_pauses_the_pictures_and_says_so_once(tmp_path: Path) -> None:
    free = [10.0]

    async def scenario() -> PictureKeeper:
        keeper = PictureKeeper(_cycle(), tmp_path / "pictures", free_mb=lambda _: free[0])
        for n in (1, 2, 3):
            if n == 3:
                free[0] = 5000.0
            keeper.keep(_capture(), OK, f"bag-{n:08d}", "t")
            await keeper.drain()
        return keeper

    with capture_logs() as logs:
        keeper = asyncio.run(scenario())
    assert [p.name for p in list_pictures(tmp_path / "pictures")] == ["bag-00000003.png"]
    assert keeper.kept == 1
    events = [(e["event"], e["log_level"]) for e in logs]
    assert events == [("pictures_paused", "warning"), ("pictures_resumed", "info")]


def test_a_picture_that_cannot_be_written_is_logged_and_nothing_raises(tmp_path: Path) -> None:
    blocker = tmp_path / "pictures"
    blocker.write_text("a file where the directory should be")

    async def scenario() -> None:
        keeper = PictureKeeper(_cycle(), blocker, free_mb=lambda _: 1e6)
        keeper.keep(_capture(), OK, "bag-00000001", "t")
        await keeper.drain()

    with capture_logs() as logs:
        asyncio.run(scenario())
    (entry,) = [e for e in logs if e["event"] == "picture_not_kept"]
    assert entry["log_level"] == "warning" and entry["picture"] == "bag-00000001"
    assert str(blocker) in entry["directory"]


def test_pictures_off_writes_nothing(tmp_path: Path) -> None:
    async def scenario() -> None:
        keeper = PictureKeeper(_cycle(pictures=False), tmp_path / "pictures", free_mb=lambda _: 1e6)
        keeper.keep(_capture(), OK, "bag-00000001", "t")
        await keeper.drain()

    asyncio.run(scenario())
    assert not (tmp_path / "pictures").exists()


def test_kept_depth_pngs_get_a_false_colour_companion_and_still_replay(tmp_path: Path) -> None:
    asyncio.run(keep_capture(_capture(), tmp_path / "captures", 5, previews=True))
    d = tmp_path / "captures" / "bag-00000001"
    assert sorted(p.name for p in d.glob("*_colour.png")) == [
        "depth_-60_colour.png", "depth_0_colour.png", "depth_60_colour.png",
    ]  # fmt: skip
    colour = cv2.imread(str(d / "depth_0_colour.png"))
    assert colour.shape == (48, 64, 3) and colour.dtype == np.uint8
    assert not colour[:5].any() and colour[5:].any()  # no data black, the rest in colour
    replay = read_capture(d)  # the companions are not frames: the capture reads as it was written
    assert [f.angle_deg for f in replay.frames] == [-60.0, 0.0, 60.0]
