"""A pyrealsense2-shaped fake: scripted depth frames, late frames and a camera that drops off the bus.

Only the surface the driver uses exists.  Errors are what librealsense raises: RuntimeError with its
messages.  Late frames advance the injected `FakeClock` by the wait they would have cost.

Played back (``config.enable_device_from_file``), the script is the recording: its options are
read-only, ``try_wait_for_frames`` returns ``(False, None)`` for a late frame, and the playback is
stopped once the script is used up.  ``recorded_streams`` and ``load_error`` say what the file holds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np
from numpy.typing import NDArray

TIMEOUT = "timeout"
UNPLUG = "unplug"  # the camera drops off: this wait fails and the next `unplugged_starts` starts fail


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    async def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


@dataclass
class _Intrinsics:
    width: int = 640
    height: int = 480
    fx: float = 386.21
    fy: float = 386.21
    ppx: float = 321.44
    ppy: float = 238.07


class _DepthFrame:
    def __init__(self, data: NDArray[np.uint16], stamp_ms: float) -> None:
        self._data, self._stamp = data, stamp_ms

    def __bool__(self) -> bool:
        return True

    def get_data(self) -> NDArray[np.uint16]:
        return self._data

    def get_timestamp(self) -> float:
        return self._stamp


class _Frameset:
    def __init__(self, depth: _DepthFrame) -> None:
        self._depth = depth

    def get_depth_frame(self) -> _DepthFrame:
        return self._depth


class _Sensor:
    def __init__(self, rs: FakeRealSense) -> None:
        self.rs = rs

    def supports(self, option: str) -> bool:
        return option in ("visual_preset", "depth_units")

    def set_option(self, option: str, value: float) -> None:
        if self.rs.playing is not None:
            raise RuntimeError("This option is read-only!")
        self.rs.options[option] = value

    def get_depth_scale(self) -> float:
        return float(self.rs.options.get("depth_units", 0.001))


class _Profile:
    def __init__(self, rs: FakeRealSense) -> None:
        self.rs = rs

    def get_device(self) -> Any:
        return SimpleNamespace(
            first_depth_sensor=lambda: _Sensor(self.rs), as_playback=lambda: _Playback(self.rs)
        )

    def get_stream(self, stream: str) -> Any:
        return SimpleNamespace(
            as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: self.rs.intr)
        )


class _Playback:
    def __init__(self, rs: FakeRealSense) -> None:
        self.rs = rs

    def set_real_time(self, real_time: bool) -> None:
        self.rs.real_time = real_time

    def current_status(self) -> str:
        return "playing" if self.rs.script else "stopped"


class _Config:
    def __init__(self, rs: FakeRealSense) -> None:
        self.rs = rs
        self.playback_file: str | None = None

    def enable_device(self, serial: str) -> None:
        self.rs.devices_enabled.append(serial)

    def enable_device_from_file(self, path: str, repeat_playback: bool = True) -> None:
        self.playback_file = path
        self.rs.playback_files.append((path, repeat_playback))

    def enable_stream(self, stream: str, *args: Any) -> None:
        self.rs.streams.append((stream, *args))


class _RecordedDevice:
    def __init__(self, streams: tuple[str, ...]) -> None:
        self.streams = streams

    def query_sensors(self) -> list[Any]:
        profiles = [SimpleNamespace(stream_name=lambda s=s: s) for s in self.streams]
        return [SimpleNamespace(get_stream_profiles=lambda: profiles)] if profiles else []


class _Context:
    def __init__(self, rs: FakeRealSense) -> None:
        self.rs = rs

    def load_device(self, path: str) -> _RecordedDevice:
        if self.rs.load_error is not None:
            raise RuntimeError(self.rs.load_error)
        return _RecordedDevice(self.rs.recorded_streams)

    def unload_device(self, path: str) -> None:
        self.rs.unloaded.append(path)


class _Pipeline:
    def __init__(self, rs: FakeRealSense) -> None:
        self.rs = rs

    def start(self, cfg: _Config) -> _Profile:
        if cfg.playback_file is not None:
            if self.rs.load_error is not None:
                raise RuntimeError(
                    f'Failed to resolve request. Request to enable_device_from_file("{cfg.playback_file}") '
                    f"was invalid, Reason: {self.rs.load_error}"
                )
            if "Depth" not in self.rs.recorded_streams:
                raise RuntimeError("Couldn't resolve requests")
            self.rs.playing = cfg.playback_file
        if self.rs.unplugged_starts > 0:
            self.rs.unplugged_starts -= 1
            raise RuntimeError("No device connected")
        self.rs.starts += 1
        return _Profile(self.rs)

    def stop(self) -> None:
        self.rs.stops += 1

    def wait_for_frames(self, timeout_ms: int = 5000) -> _Frameset:
        rs = self.rs
        rs.waits.append(timeout_ms)
        if rs.warmup_left > 0:  # warm-up frames after a start come from the camera, not the script
            rs.warmup_left -= 1
            return _Frameset(_DepthFrame(np.zeros((rs.intr.height, rs.intr.width), np.uint16), 0.0))
        if not rs.script:
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        event = rs.script.pop(0)
        if isinstance(event, str) and event == TIMEOUT:
            if rs.clock is not None:
                rs.clock.now += timeout_ms / 1000.0
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        if isinstance(event, str) and event == UNPLUG:
            rs.unplugged_starts = rs.unplug_for
            raise RuntimeError("No device connected")
        rs.frame_no += 1
        return _Frameset(_DepthFrame(event, 1000.0 * rs.frame_no / 30.0))

    def try_wait_for_frames(self, timeout_ms: int = 5000) -> tuple[bool, _Frameset | None]:
        rs = self.rs
        late = bool(rs.script) and isinstance(rs.script[0], str) and rs.script[0] == TIMEOUT
        if not rs.script or late:
            rs.waits.append(timeout_ms)
            if rs.script:
                rs.script.pop(0)
                if rs.clock is not None:
                    rs.clock.now += timeout_ms / 1000.0
            return False, None
        return True, self.wait_for_frames(timeout_ms)


@dataclass
class FakeRealSense:
    """Stands in for the `pyrealsense2` module."""

    script: list[Any] = field(default_factory=list)
    clock: FakeClock | None = None
    intr: _Intrinsics = field(default_factory=_Intrinsics)
    warmup_frames: int = 0
    unplug_for: int = 1
    unplugged_starts: int = 0
    starts: int = 0
    stops: int = 0
    frame_no: int = 0
    warmup_left: int = 0
    waits: list[int] = field(default_factory=list)
    options: dict[str, float] = field(default_factory=dict)
    streams: list[tuple[Any, ...]] = field(default_factory=list)
    devices_enabled: list[str] = field(default_factory=list)
    # Playback: what the recording holds, or the error the SDK gives for the file.
    recorded_streams: tuple[str, ...] = ("Depth",)
    load_error: str | None = None
    playback_files: list[tuple[str, bool]] = field(default_factory=list)
    playing: str | None = None
    real_time: bool | None = None
    unloaded: list[str] = field(default_factory=list)

    stream = SimpleNamespace(depth="depth")
    format = SimpleNamespace(z16="z16")
    option = SimpleNamespace(visual_preset="visual_preset", depth_units="depth_units")
    playback_status = SimpleNamespace(playing="playing", stopped="stopped")
    rs400_visual_preset = SimpleNamespace(
        default=1, hand=2, high_accuracy=3, high_density=4, medium_density=5
    )

    def pipeline(self) -> _Pipeline:
        return _Pipeline(self)

    def config(self) -> _Config:
        return _Config(self)

    def context(self) -> _Context:
        return _Context(self)


def scene_frames(n: int, rng: np.random.Generator, units_m: float = 0.0001) -> list[NDArray[np.uint16]]:
    """``n`` depth frames of a belt at 0.60 m with a box top at 0.50 m, noisy, with scattered dropouts."""
    z = np.full((480, 640), 0.60)
    z[180:300, 240:400] = 0.50
    out = []
    for _ in range(n):
        noisy = z + rng.normal(0.0, 0.0008, z.shape)
        raw = np.round(noisy / units_m).astype(np.uint16)
        raw[rng.random(z.shape) < 0.02] = 0
        raw[:, :40] = 0  # the D4xx left band without stereo overlap
        out.append(raw)
    return out
