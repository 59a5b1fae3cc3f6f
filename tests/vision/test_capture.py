"""The edge-capture/1 reader and writer: round trips, and a clear error for every kind of bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.errors import CaptureError
from edge.vision.capture import Capture, CaptureFrame, Intrinsics, read_capture, write_capture
from edge.vision.pose import rig_camera_to_world
from tests.conftest import FIXTURES

INTR = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)


def small_capture() -> Capture:
    rng = np.random.default_rng(0)
    frames = [
        CaptureFrame(
            a,
            rng.uniform(0.4, 0.6, (48, 64)).astype(np.float32),
            rig_camera_to_world(a, 0.5, 0.05),
            timestamp=float(i),
            name=f"depth_{i}.png",
        )
        for i, a in enumerate((-60.0, 0.0, 60.0))
    ]
    return Capture(INTR, frames)


@pytest.fixture
def good(tmp_path: Path) -> Path:
    return write_capture(tmp_path / "cap", small_capture())


def test_round_trip_keeps_depth_to_the_millimetre_and_poses_exactly(good: Path) -> None:
    original = small_capture()
    back = read_capture(good)
    assert back.intrinsics == INTR
    assert [f.angle_deg for f in back.frames] == [-60.0, 0.0, 60.0]
    for a, b in zip(original.frames, back.frames, strict=True):
        assert np.max(np.abs(a.depth_m - b.depth_m)) <= 0.0005 + 1e-6
        assert b.camera_to_world is not None
        np.testing.assert_allclose(b.camera_to_world, a.camera_to_world, atol=1e-8)
        assert b.timestamp == a.timestamp


def test_committed_fixture_reads() -> None:
    cap = read_capture(FIXTURES / "capture-320")
    assert cap.intrinsics.width == 320 and len(cap.frames) == 3
    assert all(f.camera_to_world is not None for f in cap.frames)


def test_frames_without_pose_read_as_none(good: Path) -> None:
    doc = json.loads((good / "capture.json").read_text())
    for fr in doc["frames"]:
        del fr["camera_to_world"]
    (good / "capture.json").write_text(json.dumps(doc))
    assert all(f.camera_to_world is None for f in read_capture(good).frames)


def _edit(path: Path, edit: object) -> None:
    doc = json.loads((path / "capture.json").read_text())
    edit(doc)  # type: ignore[operator]
    (path / "capture.json").write_text(json.dumps(doc))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(format="edge-capture/9"), "unknown format 'edge-capture/9'"),
        (lambda d: d.update(frames=[]), "'frames' must be a non-empty list"),
        (lambda d: d.pop("intrinsics"), "'intrinsics' must be an object"),
        (lambda d: d["intrinsics"].pop("fx"), "intrinsics is missing fx"),
        (lambda d: d["intrinsics"].update(fx=-1), "intrinsics.fx must be positive"),
        (lambda d: d["intrinsics"].update(width=True), "intrinsics.width must be an integer"),
        (lambda d: d.update(depth_scale=0), "depth_scale must be positive"),
        (lambda d: d["frames"][1].update(angle_deg=-60), "angle_deg -60.0 appears twice"),
        (lambda d: d["frames"][0].update(angle_deg=120), "angle_deg 120.0 is outside -90..90"),
        (lambda d: d["frames"][0].update(angle_deg="up"), "angle_deg must be a finite number"),
        (
            lambda d: d["frames"][0].update(depth="../x.png"),
            "must be a relative file name inside the capture",
        ),
        (lambda d: d["frames"][0].update(depth="nope.png"), "nope.png: depth image not found"),
        (
            lambda d: d["frames"][0].update(camera_to_world=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]),
            "camera_to_world must be 4×4",
        ),
        (lambda d: d["frames"][0]["camera_to_world"][0].__setitem__(0, float("nan")), "contains NaN"),
        (lambda d: d["frames"][0]["camera_to_world"][0].__setitem__(0, 2.0), "not orthonormal"),
        (lambda d: d["frames"][0].update(camera_to_world="eye"), "camera_to_world"),
    ],
)
def test_bad_manifest_is_named(good: Path, edit: object, message: str) -> None:
    _edit(good, edit)
    with pytest.raises(CaptureError) as info:
        read_capture(good)
    assert message in str(info.value)
    assert "capture.json" in str(info.value) or ".png" in str(info.value)


def test_invalid_json_names_line_and_column(good: Path) -> None:
    (good / "capture.json").write_text('{"format": "edge-capture/1",\n  "frames": [}')
    with pytest.raises(CaptureError, match=r"capture.json: invalid JSON at line 2 column"):
        read_capture(good)


def test_missing_directory_and_manifest(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match="capture directory not found"):
        read_capture(tmp_path / "absent")
    (tmp_path / "file").write_text("x")
    with pytest.raises(CaptureError, match="not a directory"):
        read_capture(tmp_path / "file")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureError, match=r"capture\.json: missing"):
        read_capture(tmp_path / "empty")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "depth image is empty"),
        (b"\x89PNG\r\n\x1a\n garbage", "not a readable PNG"),
        (None, "depth must be 16-bit, got 8-bit"),
        ("rgb", "depth must be single-channel, got 3 channels"),
        ("size", "depth is 32×48, intrinsics say 64×48"),
    ],
)
def test_bad_depth_png_is_named(good: Path, content: bytes | str | None, message: str) -> None:
    target = good / "depth_1.png"
    if content is None:
        cv2.imwrite(str(target), np.zeros((48, 64), np.uint8))
    elif content == "rgb":
        cv2.imwrite(str(target), np.zeros((48, 64, 3), np.uint16))
    elif content == "size":
        cv2.imwrite(str(target), np.zeros((48, 32), np.uint16))
    else:
        assert isinstance(content, bytes)
        target.write_bytes(content)
    with pytest.raises(CaptureError) as info:
        read_capture(good)
    assert "depth_1.png" in str(info.value) and message in str(info.value)


def test_writer_creates_directory_and_writer_output_is_readable(tmp_path: Path) -> None:
    src = FIXTURES / "capture-320"
    dst = tmp_path / "nested" / "copy"
    write_capture(dst, read_capture(src))
    again = read_capture(dst)
    assert len(again.frames) == 3
    shutil.rmtree(dst)
