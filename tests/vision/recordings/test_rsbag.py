"""RealSense recordings made here with the SDK, played back through the rig's camera driver."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from edge.vision.capture import Intrinsics, read_capture
from edge.vision.recordings import RecordingError, read_view
from edge.vision.recordings.base import ReadOptions
from edge.vision.recordings.importer import ImportRequest, import_capture
from edge.vision.sim import random_scene, simulate_capture
from tests.vision.recordings.realsense_files import record_db3, to_units, write_ros1_bag

if os.environ.get("EDGE_REQUIRE_REALSENSE") == "1":
    import pyrealsense2  # noqa: F401  (CI: the dev extra installs it; a broken SDK must fail, not skip)
else:
    pytest.importorskip("pyrealsense2")

UNITS_M = 0.0001
# The driver scales by the recording's depth units, stored as a float32 (9.9999997e-05).
QUANTUM_M = UNITS_M / 2 + 1e-6


@dataclass(frozen=True)
class Scene:
    depth_m: NDArray[np.float32]
    intrinsics: Intrinsics

    @property
    def raw(self) -> NDArray[np.uint16]:
        return to_units(self.depth_m, UNITS_M)


@pytest.fixture(scope="module")
def scene() -> Scene:
    """One 640×480 view of a simulated bag on the belt, as the rig's camera sees it."""
    rng = np.random.default_rng(7)
    capture = simulate_capture(random_scene(rng, angles_deg=(0.0,)), rng)
    return Scene(capture.frames[0].depth_m.astype(np.float32), capture.intrinsics)


def _noisy(raw: NDArray[np.uint16], seed: int) -> NDArray[np.uint16]:
    rng = np.random.default_rng(seed)
    out = raw.astype(np.int32) + rng.integers(-300, 300, raw.shape)  # ±30 mm
    out[raw == 0] = 0
    out[rng.random(raw.shape) < 0.05] = 0  # dropouts
    return np.clip(out, 0, 65535).astype(np.uint16)


def _message(path: Path, problem: str) -> str:
    return "^" + re.escape(f"{path}: {problem}")


def test_a_db3_recording_reads_back_as_recorded(tmp_path: Path, scene: Scene) -> None:
    # A first frame the same as the rest: the view does not depend on whether playback keeps it.
    path = record_db3(tmp_path / "bag.db3", [scene.raw] * 4, scene.intrinsics, units_m=UNITS_M)
    view = read_view(path, ReadOptions(frames=3))
    assert view.source == str(path) and view.frames_averaged == 3
    assert view.intrinsics == scene.intrinsics
    assert view.depth_m.dtype == np.float32 and view.depth_m.shape == (480, 640)
    assert np.array_equal(view.depth_m > 0, scene.depth_m > 0)  # no data stays no data
    assert float(np.max(np.abs(view.depth_m - scene.depth_m))) <= QUANTUM_M
    assert view.timestamp is not None and view.timestamp > 1.0  # the recorded frames' clock, in s
    assert view.notes[0].startswith("RealSense rosbag2 .db3 played back by pyrealsense2 2.")
    assert view.notes[1:] == ("depth scale 0.0001 m per unit", "per-pixel median of 3 frames")


def test_the_view_is_the_median_and_a_noisy_frame_between_does_not_show(tmp_path: Path, scene: Scene) -> None:
    frames = [scene.raw, scene.raw, _noisy(scene.raw, 1), scene.raw, _noisy(scene.raw, 2)]
    path = record_db3(tmp_path / "noisy.db3", frames, scene.intrinsics, units_m=UNITS_M)
    view = read_view(path, ReadOptions(frames=3))  # two clean frames and the noisy one
    assert view.frames_averaged == 3
    assert float(np.max(np.abs(view.depth_m - scene.depth_m))) <= QUANTUM_M


def test_a_recording_shorter_than_asked_gives_the_median_of_all_it_holds(
    tmp_path: Path, scene: Scene
) -> None:
    path = record_db3(tmp_path / "short.db3", [scene.raw] * 2, scene.intrinsics, units_m=UNITS_M)
    view = read_view(path, ReadOptions(frames=5))
    assert view.frames_averaged == 2
    assert view.notes[2:] == (
        "per-pixel median of 2 frames",
        "the recording holds only 2 depth frames, not 5",
    )
    assert float(np.max(np.abs(view.depth_m - scene.depth_m))) <= QUANTUM_M


def test_import_writes_a_capture_that_reads_back(tmp_path: Path, scene: Scene) -> None:
    path = record_db3(tmp_path / "view.db3", [scene.raw] * 4, scene.intrinsics, units_m=UNITS_M)
    result = import_capture(
        ImportRequest([path], tmp_path / "capture", options=ReadOptions(frames=3), angles_deg=[0.0])
    )
    capture = read_capture(result.directory)
    assert capture.intrinsics == scene.intrinsics and len(capture.frames) == 1
    assert capture.frames[0].angle_deg == 0.0 and capture.frames[0].camera_to_world is None
    assert float(np.max(np.abs(capture.frames[0].depth_m - scene.depth_m))) <= QUANTUM_M + 0.0001
    (view,) = result.provenance["views"]
    assert view["source"] == str(path) and view["frames_averaged"] == 3
    assert "per-pixel median of 3 frames" in view["notes"]


def test_a_ros1_bag_as_older_viewers_wrote_plays_through_the_same_path(tmp_path: Path, scene: Scene) -> None:
    pytest.importorskip("rosbags")
    frames = [scene.raw, _noisy(scene.raw, 3), scene.raw]
    path = write_ros1_bag(tmp_path / "viewer.bag", frames, scene.intrinsics, units_m=UNITS_M)
    view = read_view(path, ReadOptions(frames=15))
    assert view.intrinsics == scene.intrinsics and view.frames_averaged == 3
    assert float(np.max(np.abs(view.depth_m - scene.depth_m))) <= QUANTUM_M
    assert view.notes[0].startswith("RealSense ROS1 .bag played back by pyrealsense2")
    assert view.notes[-1] == "the recording holds only 3 depth frames, not 15"
    assert view.timestamp == pytest.approx(1.0 + 2 / 30.0, abs=1e-6)  # the last frame's header stamp


def test_a_ros1_bag_with_a_depth_stream_and_no_frame_is_refused(tmp_path: Path, scene: Scene) -> None:
    pytest.importorskip("rosbags")
    path = write_ros1_bag(tmp_path / "noframes.bag", [], scene.intrinsics)
    with pytest.raises(RecordingError, match=_message(path, "the recording holds no depth frame") + "$"):
        read_view(path)


# --- files that are not (whole) recordings --------------------------------------------------------


def test_an_empty_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "empty.db3"
    path.write_bytes(b"")
    with pytest.raises(RecordingError, match=_message(path, "the file is empty (0 bytes)") + "$"):
        read_view(path)


def test_a_recording_of_no_stream_is_empty(tmp_path: Path, scene: Scene) -> None:
    path = record_db3(tmp_path / "nothing.db3", [], scene.intrinsics)
    with pytest.raises(
        RecordingError, match=_message(path, "the recording is empty: it holds no streams") + "$"
    ):
        read_view(path)


def test_a_recording_without_depth_names_what_it_holds(tmp_path: Path) -> None:
    intr = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    path = record_db3(tmp_path / "colour.db3", [np.zeros((48, 64, 3), np.uint8)] * 2, intr, stream="color")
    with pytest.raises(
        RecordingError, match=_message(path, "the recording has no depth stream (it holds Color)") + "$"
    ):
        read_view(path)


def test_a_text_file_named_db3_is_not_a_recording(tmp_path: Path) -> None:
    path = tmp_path / "notes.db3"
    path.write_text("depth recording of bag 17\n")
    problem = f"the RealSense SDK cannot read it: Failed to open .db3 file '{path}'"
    with pytest.raises(RecordingError, match=_message(path, problem)) as err:
        read_view(path)
    assert str(err.value).endswith("file is not a database")


def test_a_truncated_recording_is_refused(tmp_path: Path, scene: Scene) -> None:
    whole = record_db3(tmp_path / "whole.db3", [scene.raw] * 3, scene.intrinsics)
    path = tmp_path / "cut.db3"
    data = whole.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    problem = f"the RealSense SDK cannot read it: Failed to open .db3 file '{path}'"
    with pytest.raises(RecordingError, match=_message(path, problem)) as err:
        read_view(path)
    assert str(err.value).endswith("database disk image is malformed")


def test_a_garbage_bag_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "garbage.bag"
    path.write_bytes(bytes(range(256)) * 8)
    problem = "the RealSense SDK cannot read it: Failed to create ros reader: Error reading version line"
    with pytest.raises(RecordingError, match=_message(path, problem) + "$"):
        read_view(path)


def test_frames_must_be_positive(tmp_path: Path, scene: Scene) -> None:
    path = record_db3(tmp_path / "one.db3", [scene.raw] * 2, scene.intrinsics)
    with pytest.raises(RecordingError, match=_message(path, "frames must be at least 1, got 0") + "$"):
        read_view(path, ReadOptions(frames=0))
