"""The replay camera: recorded captures served view by view at the rail's angle."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from edge.vision.camera import camera_options, open_configured_camera
from edge.vision.camera.base import CameraError
from edge.vision.camera.config import CameraSection
from edge.vision.camera.replay import ReplayCamera, find_captures, open_replay
from edge.vision.capture import read_capture

pytestmark = pytest.mark.anyio

FIXTURE = Path(__file__).parents[2] / "fixtures" / "capture-320"


async def _no_sleep(seconds: float) -> None:
    return None


def _two_captures(tmp_path: Path) -> Path:
    root = tmp_path / "captures"
    for name in ("bag-2", "bag-1"):
        shutil.copytree(FIXTURE, root / name)
    (root / "notes").mkdir()  # not a capture: skipped
    return root


async def test_serves_the_view_nearest_the_rail_then_moves_to_the_next_capture(tmp_path: Path) -> None:
    root = _two_captures(tmp_path)
    angle = [0.0]
    cam = ReplayCamera(find_captures(root), lambda: angle[0], sleep=_no_sleep, loop=False)
    expected = read_capture(FIXTURE)
    for a in (-60.0, 0.0, 60.0):
        angle[0] = a + 0.4  # the rail settles within tolerance of the nominal angle
        img = await cam.grab()
        ref = next(f for f in expected.frames if f.angle_deg == a)
        assert np.array_equal(img.depth_m, ref.depth_m)
        assert img.intrinsics == expected.intrinsics
    assert cam.played == 1 and "2/2" in repr(cam), "bag-1 played, bag-2 is current (name order)"
    for a in (-60.0, 0.0, 60.0):
        angle[0] = a
        await cam.grab()
    with pytest.raises(CameraError, match="replay camera is closed"):
        await cam.grab()  # loop = false: everything was played


async def test_a_rail_angle_with_no_recorded_view_is_refused_with_the_views(tmp_path: Path) -> None:
    cam = ReplayCamera([FIXTURE], lambda: 30.0, sleep=_no_sleep)
    with pytest.raises(
        CameraError, match=r"no view within 2 deg of the rail at 30.0 deg \(views at -60, 0, 60 deg\)"
    ):
        await cam.grab()


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ("missing", r"camera\.replay\.captures '.*missing': not a directory"),
        ("empty", r"camera\.replay\.captures '.*empty': no edge-capture/1 directory"),
        ("corrupt", r"replay camera: .*capture\.json"),
        ("unset", r"camera\.replay\.captures is empty"),
    ],
)
async def test_bad_replay_sources_are_clear_errors(tmp_path: Path, setup: str, message: str) -> None:
    path = tmp_path / setup
    if setup == "empty":
        path.mkdir()
    elif setup == "corrupt":
        shutil.copytree(FIXTURE, path)
        (path / "capture.json").write_text("{ not json")
    with pytest.raises(CameraError, match=message):
        await open_replay(captures="" if setup == "unset" else path, angle_deg=lambda: 0.0)


async def test_captures_from_two_cameras_are_not_mixed(tmp_path: Path) -> None:
    root = _two_captures(tmp_path)
    meta = json.loads((root / "bag-2" / "capture.json").read_text())
    meta["intrinsics"]["fx"] = 200.0
    (root / "bag-2" / "capture.json").write_text(json.dumps(meta))
    angle = [-60.0]
    cam = ReplayCamera(find_captures(root), lambda: angle[0], sleep=_no_sleep)
    await cam.grab()
    angle[0] = 0.0
    await cam.grab()
    angle[0] = 60.0
    with pytest.raises(CameraError, match="other intrinsics than the captures before it"):
        await cam.grab()


async def test_config_picks_the_driver_and_maps_its_options(tmp_path: Path) -> None:
    cfg = CameraSection.model_validate({"driver": "replay", "replay": {"captures": str(FIXTURE)}})
    cam = await open_configured_camera(cfg, angle_deg=lambda: 0.0)
    assert isinstance(cam, ReplayCamera)
    await cam.aclose()
    rs = CameraSection.model_validate({"realsense": {"serial": "", "preset": "high_accuracy"}})
    opts = camera_options(rs, angle_deg=lambda: 0.0)
    assert opts["serial"] is None and opts["preset"] == "high_accuracy"


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ({"driver": "kinect"}, "camera.driver"),
        ({"realsense": {"preset": "far"}}, "camera.realsense.preset"),
        ({"realsense": {"frame_timeout_s": 0}}, "camera.realsense.frame_timeout_s"),
        ({"replay": {"max_angle_gap_deg": 45}}, "camera.replay.max_angle_gap_deg"),
        ({"replay": {"folder": "/tmp"}}, "camera.replay.folder"),
    ],
)
def test_bad_camera_config_names_the_key(section: dict[str, object], key: str) -> None:
    from edge.config import config_from_dict
    from edge.errors import ConfigError

    with pytest.raises(ConfigError, match=re.escape(key)):
        config_from_dict({"camera": section})
