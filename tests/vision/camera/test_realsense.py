from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from edge.vision.camera import open_camera
from edge.vision.camera.base import CameraError, CameraTimeout
from edge.vision.camera.realsense import RealSenseCamera, RecordingEnded, median_depth
from tests.vision.camera.fake_rs import TIMEOUT, UNPLUG, FakeClock, FakeRealSense, _Intrinsics, scene_frames

pytestmark = pytest.mark.anyio


def _camera(rs: FakeRealSense, clock: FakeClock, **kw: object) -> RealSenseCamera:
    rs.clock = clock
    return RealSenseCamera(rs=rs, clock=clock, sleep=clock.sleep, warmup_frames=0, **kw)  # type: ignore[arg-type]


async def test_open_configures_depth_640x480_close_range_and_reads_intrinsics() -> None:
    rs, clock = FakeRealSense(), FakeClock()
    cam = await _camera(rs, clock, serial="123456789").open()
    assert rs.streams == [("depth", 640, 480, "z16", 30)]
    assert rs.devices_enabled == ["123456789"]
    assert rs.options == {"visual_preset": 2.0, "depth_units": 0.0001}  # "hand": Intel's short-range preset
    i = cam.intrinsics
    assert (i.width, i.height, i.fx, i.fy, i.cx, i.cy) == (640, 480, 386.21, 386.21, 321.44, 238.07)
    await cam.aclose()
    await cam.aclose()  # always safe
    assert rs.stops == 1


async def test_grab_is_the_median_of_several_frames_in_metres() -> None:
    frames = scene_frames(5, np.random.default_rng(1))
    rs, clock = FakeRealSense(script=list(frames)), FakeClock()
    cam = await _camera(rs, clock).open()
    img = await cam.grab(average=5)
    assert img.frames_averaged == 5 and img.depth_m.dtype == np.float32
    stack = np.stack(frames).astype(np.float64) * 0.0001
    px = (100, 100)
    vals = stack[:, px[0], px[1]]
    assert img.depth_m[px] == pytest.approx(float(np.median(vals[vals > 0])), abs=1e-6)
    # Averaging beats one frame: the belt's scatter shrinks.
    belt = img.depth_m[50:150, 100:200]
    single = stack[0, 50:150, 100:200]
    assert float(np.std(belt[belt > 0])) < 0.8 * float(np.std(single[single > 0]))
    assert float(np.median(img.depth_m[200:280, 260:380])) == pytest.approx(0.50, abs=0.0005)
    assert np.all(img.depth_m[:, :40] == 0.0)  # no data stays no data


def test_median_needs_data_in_half_the_frames() -> None:
    a = np.array([[0.5, 0.0]], np.float32)
    b = np.array([[0.7, 0.0]], np.float32)
    c = np.array([[0.6, 0.4]], np.float32)
    out = median_depth([a, b, c])
    assert out[0, 0] == pytest.approx(0.6)
    assert out[0, 1] == 0.0  # one reading of three is a dropout-prone pixel, not data


async def test_a_late_frame_reconnects_and_the_grab_succeeds() -> None:
    rs, clock = FakeRealSense(script=[TIMEOUT, *scene_frames(3, np.random.default_rng(2))]), FakeClock()
    cam = await _camera(rs, clock, reconnect_delay_s=0.5).open()
    img = await cam.grab(average=3, timeout_s=5.0)
    assert img.frames_averaged == 3
    assert cam.reconnects == 1 and rs.starts == 2 and rs.stops == 1
    assert clock.sleeps == [0.5]


async def test_frames_that_never_come_are_a_camera_timeout() -> None:
    rs, clock = FakeRealSense(script=[TIMEOUT] * 10), FakeClock()
    cam = await _camera(rs, clock, reconnect_attempts=2, reconnect_delay_s=0.1).open()
    with pytest.raises(
        CameraTimeout, match=r"^RealSense: no frame within 5 s \(Frame didn't arrive within 1000\)$"
    ):
        await cam.grab(average=1, timeout_s=5.0)
    assert cam.reconnects == 2 and rs.waits == [1000, 1000, 1000]


async def test_deadline_bounds_the_whole_grab() -> None:
    rs, clock = FakeRealSense(script=[TIMEOUT, TIMEOUT]), FakeClock()
    cam = await _camera(rs, clock, reconnect_attempts=5, reconnect_delay_s=0.1).open()
    with pytest.raises(CameraTimeout, match=r"0 of 4 frames within 1\.5 s \(last error: Frame didn't arrive"):
        await cam.grab(average=4, timeout_s=1.5)
    assert rs.waits == [1000, 400]  # never waits past the grab's own deadline


async def test_camera_unplugged_and_back_is_a_reconnect() -> None:
    frames = scene_frames(4, np.random.default_rng(3))
    rs, clock = FakeRealSense(script=[frames[0], UNPLUG, *frames[1:]], unplug_for=2), FakeClock()
    cam = await _camera(rs, clock, reconnect_attempts=4, reconnect_delay_s=1.0).open()
    img = await cam.grab(average=3, timeout_s=30.0)
    # The set restarts after the reconnect: the rig must be still across one median.
    assert img.frames_averaged == 3 and rs.frame_no == 4
    assert cam.reconnects == 3  # one lost wait, two failed starts while unplugged
    assert rs.starts == 2


async def test_camera_gone_for_good_is_a_camera_error() -> None:
    rs, clock = FakeRealSense(script=[UNPLUG], unplug_for=100), FakeClock()
    cam = await _camera(rs, clock, serial="8086", reconnect_attempts=3).open()
    with pytest.raises(
        CameraError, match=r"^RealSense 8086: camera lost after 3 reconnects \(No device connected\)$"
    ):
        await cam.grab(timeout_s=60.0)


async def test_open_without_a_camera_names_it() -> None:
    rs, clock = FakeRealSense(unplugged_starts=100), FakeClock()
    with pytest.raises(
        CameraError, match=r"^RealSense: start failed after 2 reconnects \(No device connected\)$"
    ):
        await _camera(rs, clock, reconnect_attempts=2).open()
    assert clock.sleeps == [1.0, 1.0]


async def test_wrong_frame_size_is_refused() -> None:
    rs, clock = FakeRealSense(script=[np.zeros((240, 320), np.uint16)]), FakeClock()
    cam = await _camera(rs, clock).open()
    with pytest.raises(CameraError, match="depth frame is 320×240, expected 640×480"):
        await cam.grab()


async def test_warmup_frames_are_discarded_on_open() -> None:
    rs, clock = FakeRealSense(warmup_left=5), FakeClock()
    rs.clock = clock
    cam = await RealSenseCamera(rs=rs, clock=clock, sleep=clock.sleep, warmup_frames=5).open()
    assert len(rs.waits) == 5 and rs.warmup_left == 0
    await cam.aclose()


def test_unknown_preset_is_refused() -> None:
    with pytest.raises(CameraError, match="realsense preset 'macro' is not one of default, hand"):
        RealSenseCamera(rs=FakeRealSense(), preset="macro")


async def test_factory_picks_the_driver_by_name() -> None:
    rs, clock = FakeRealSense(), FakeClock()
    cam = await open_camera("realsense", rs=rs, clock=clock, sleep=clock.sleep, warmup_frames=0)
    assert isinstance(cam, RealSenseCamera) and cam.intrinsics.fx == 386.21
    await cam.aclose()


async def test_factory_refuses_an_unknown_driver() -> None:
    with pytest.raises(CameraError, match=r"unknown camera driver 'kinect' \(known: realsense"):
        await open_camera("kinect")


async def test_without_pyrealsense2_the_error_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # `import pyrealsense2` fails as if absent
    with pytest.raises(CameraError, match=r"needs pyrealsense2: pip install 'edge-bagdim\[realsense\]'"):
        await open_camera("realsense")


def test_camera_package_does_not_import_the_driver() -> None:
    code = "import sys, edge.vision.camera; print('edge.vision.camera.realsense' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --- playback: a recording through the same driver ------------------------------------------------


def _playback(
    rs: FakeRealSense, clock: FakeClock, path: str = "rec/bag.db3", **kw: object
) -> RealSenseCamera:
    rs.clock = clock
    return RealSenseCamera(rs=rs, clock=clock, sleep=clock.sleep, playback_file=path, **kw)  # type: ignore[arg-type]


async def test_playback_opens_the_file_at_its_own_resolution_and_sets_nothing() -> None:
    intr = _Intrinsics(width=320, height=240, fx=193.1, fy=193.1, ppx=160.7, ppy=119.0)
    rs, clock = FakeRealSense(intr=intr), FakeClock()
    cam = await _playback(rs, clock, serial="123", warmup_frames=10, preset="high_accuracy").open()
    assert rs.playback_files == [("rec/bag.db3", False)]  # played once, not looped
    assert rs.streams == [("depth",)] and rs.devices_enabled == []  # the recording's stream, no camera
    assert rs.real_time is False  # every recorded frame, as fast as they are read
    assert rs.options == {} and rs.waits == []  # its options are read-only; no warm-up
    assert (cam.width, cam.height, cam.intrinsics.fx, cam.depth_scale_m) == (320, 240, 193.1, 0.001)
    assert cam.name == "rec/bag.db3" and repr(cam) == "RealSenseCamera(playback='rec/bag.db3', 320x240, open)"
    await cam.aclose()
    assert rs.stops == 1


async def test_playback_grabs_the_median_and_the_end_is_recording_ended() -> None:
    frames = scene_frames(4, np.random.default_rng(4))
    rs, clock = FakeRealSense(script=list(frames)), FakeClock()
    cam = await _playback(rs, clock).open()
    img = await cam.grab(average=3)
    expected = median_depth([f.astype(np.float32) * np.float32(0.001) for f in frames[:3]])
    assert img.frames_averaged == 3 and np.array_equal(img.depth_m, expected)
    with pytest.raises(
        RecordingEnded, match=r"^rec/bag\.db3: the recording ended after 4 depth frames$"
    ) as end:
        await cam.grab(average=2)
    assert end.value.frames == 4
    assert rs.starts == 1 and cam.reconnects == 0 and clock.sleeps == []  # a file is not reconnected


async def test_an_empty_playback_ends_at_once() -> None:
    rs, clock = FakeRealSense(), FakeClock()
    cam = await _playback(rs, clock).open()
    with pytest.raises(RecordingEnded, match=r"ended after 0 depth frames$"):
        await cam.grab()
    assert rs.waits == [50, 50]  # one slice, then a last look once the playback has stopped


async def test_a_slow_frame_is_waited_for_and_a_stalled_playback_times_out_without_reconnects() -> None:
    rs, clock = (
        FakeRealSense(script=[TIMEOUT, TIMEOUT, *scene_frames(1, np.random.default_rng(5)), *[TIMEOUT] * 40]),
        FakeClock(),
    )
    cam = await _playback(rs, clock, frame_timeout_s=1.0).open()
    img = await cam.grab(timeout_s=10.0)
    assert img.frames_averaged == 1 and rs.waits[:3] == [50, 50, 50]
    with pytest.raises(
        CameraTimeout,
        match=r"^rec/bag\.db3: no frame from the recording \(Frame didn't arrive within 1000\)$",
    ):
        await cam.grab(timeout_s=10.0)
    assert rs.starts == 1 and cam.reconnects == 0 and clock.sleeps == []


@pytest.mark.parametrize(
    ("streams", "load_error", "problem"),
    [
        (
            ("Depth",),
            "Failed to create ros reader: Error reading version line",
            "the RealSense SDK cannot read it: Failed to create ros reader: Error reading version line",
        ),
        (("Color", "Infrared"), None, "the recording has no depth stream (it holds Color, Infrared)"),
        ((), None, "the recording is empty: it holds no streams"),
    ],
)
async def test_a_recording_that_cannot_play_says_why_at_once(
    streams: tuple[str, ...], load_error: str | None, problem: str
) -> None:
    rs, clock = FakeRealSense(recorded_streams=streams, load_error=load_error), FakeClock()
    with pytest.raises(CameraError) as err:
        await _playback(rs, clock, path="old.bag", reconnect_attempts=3).open()
    assert str(err.value) == f"old.bag: {problem}"
    assert rs.starts == 0 and clock.sleeps == []  # no reconnects
    assert rs.unloaded == ([] if load_error else ["old.bag"])
