"""Intel RealSense D4xx driver (pyrealsense2, the optional ``edge[realsense]`` extra).

Depth at 640×480 with the camera's own intrinsics; a close-range visual preset and finer depth
units; each `grab` is the per-pixel median of several frames taken while the rig is still.  A frame
that does not arrive in time, or a camera that drops off the USB bus, restarts the pipeline (a
reconnect) a few times before the error is raised as `CameraTimeout` / `CameraError`.

With ``playback_file`` the same driver plays a RealSense recording instead (a rosbag2 ``.db3`` as
pyrealsense2 2.59 records, or a ROS1 ``.bag`` as older RealSense Viewers wrote): the recording's own
resolution, intrinsics and depth units, every recorded frame in order (not real time), no options set,
no warm-up and no reconnects; reading past the last frame raises `RecordingEnded`.  `grab`, the median,
the intrinsics and the depth scale are the rig's code path, which is what a recording is played for.

pyrealsense2 blocks, so every library call runs in a worker thread.  The module object itself is
injected (``rs=``), which is how the tests drive this driver with a scripted fake and no camera.
"""

from __future__ import annotations

import asyncio
import time
import warnings
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import structlog
from numpy.typing import NDArray

from edge.vision.camera.base import CameraError, CameraTimeout, DepthImage
from edge.vision.capture import Intrinsics

log = structlog.get_logger(component="vision.camera.realsense")

# Names of the D400 visual presets (rs.rs400_visual_preset); "hand" is Intel's short-range preset.
PRESETS = ("default", "hand", "high_accuracy", "high_density", "medium_density")
CLOSE_RANGE_PRESET = "hand"
# While a recording plays, a wait for a frame is cut into slices this long, so that its end is seen at
# once (the playback stops) instead of after a whole frame timeout.
PLAYBACK_POLL_MS = 50


class RecordingEnded(CameraError):
    """A played-back recording has no frame left; ``frames`` is how many it gave since it was opened."""

    def __init__(self, message: str, frames: int) -> None:
        super().__init__(message)
        self.frames = frames


def import_pyrealsense2() -> Any:
    """The real pyrealsense2 module, or a `CameraError` saying how to install it."""
    try:
        import pyrealsense2
    except ImportError:
        raise CameraError(
            "the realsense camera driver needs pyrealsense2: pip install 'edge-bagdim[realsense]' "
            "(on a Raspberry Pi, build librealsense with its Python bindings; see docs/deployment.md)"
        ) from None
    return pyrealsense2


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _is_timeout(exc: BaseException) -> bool:
    # librealsense reports a late frame as RuntimeError("Frame didn't arrive within N").
    return "didn't arrive" in str(exc) or "timeout" in str(exc).lower()


def median_depth(frames_m: list[NDArray[np.float32]], min_valid_fraction: float = 0.5) -> NDArray[np.float32]:
    """Per-pixel median of the valid (non-zero) readings; 0 where fewer than half the frames had data."""
    stack = np.stack(frames_m).astype(np.float32)
    valid = stack > 0
    count = valid.sum(axis=0)
    masked = np.where(valid, stack, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels are expected: no data there
        med = np.nanmedian(masked, axis=0)
    keep = count >= max(1, int(np.ceil(min_valid_fraction * len(frames_m))))
    return np.where(keep, np.nan_to_num(med, nan=0.0), 0.0).astype(np.float32)


class RealSenseCamera:
    """An open D4xx depth stream, or a recording of one.  Create with `open()`; `aclose()` is always safe."""

    def __init__(
        self,
        *,
        rs: Any = None,
        serial: str | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        preset: str = CLOSE_RANGE_PRESET,
        depth_units_m: float | None = 0.0001,
        warmup_frames: int = 10,
        reconnect_attempts: int = 3,
        reconnect_delay_s: float = 1.0,
        frame_timeout_s: float = 1.0,
        playback_file: str | Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        if preset not in PRESETS:
            raise CameraError(f"realsense preset {preset!r} is not one of {', '.join(PRESETS)}")
        self._rs = rs if rs is not None else import_pyrealsense2()
        self.serial = serial
        self.width, self.height, self.fps = width, height, fps
        self.preset = preset
        self.depth_units_m = depth_units_m
        self.warmup_frames = warmup_frames
        self.reconnect_attempts = reconnect_attempts
        self.reconnect_delay_s = reconnect_delay_s
        self.frame_timeout_s = frame_timeout_s  # at 30 fps, a second without a frame means a stuck stream
        self.playback_file = Path(playback_file) if playback_file is not None else None
        self._clock = clock
        self._sleep = sleep
        self._pipe: Any = None
        self._playback: Any = None  # the SDK's playback device while a recording is open
        self._intrinsics: Intrinsics | None = None
        self._depth_scale = 0.001
        self.reconnects = 0
        self.frames_read = 0  # depth frames read since the stream (or the recording) was opened

    def __repr__(self) -> str:
        state = "open" if self._pipe is not None else "closed"
        source = f"playback={str(self.playback_file)!r}" if self.playback_file else f"serial={self.serial!r}"
        return f"RealSenseCamera({source}, {self.width}x{self.height}, {state})"

    @property
    def name(self) -> str:
        if self.playback_file is not None:
            return str(self.playback_file)  # errors then read "FILE: what is wrong", as a recording's do
        return f"RealSense {self.serial}" if self.serial else "RealSense"

    @property
    def depth_scale_m(self) -> float:
        """Metres per depth unit of the open stream (the camera's, or the recording's)."""
        return self._depth_scale

    @property
    def intrinsics(self) -> Intrinsics:
        if self._intrinsics is None:
            raise CameraError(f"{self.name}: camera is not open")
        return self._intrinsics

    async def open(self) -> RealSenseCamera:
        """Start the stream (reconnecting as configured) and let auto-exposure settle.

        A recording is opened once: a file that cannot be played is a `CameraError` saying why.
        """
        if self.playback_file is not None:
            await asyncio.to_thread(self._start_blocking)
        else:
            await self._with_reconnects(self._start_blocking, "start")
        return self

    # --- blocking parts, run in a worker thread ---------------------------------------------------

    def _start_blocking(self) -> None:
        rs = self._rs
        pipe = rs.pipeline()
        cfg = rs.config()
        playback = self.playback_file is not None
        if playback:
            cfg.enable_device_from_file(str(self.playback_file), repeat_playback=False)
            cfg.enable_stream(rs.stream.depth)  # at whatever resolution and rate it was recorded
        else:
            if self.serial:
                cfg.enable_device(self.serial)
            cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        try:
            profile = pipe.start(cfg)
        except RuntimeError as exc:
            if not playback:
                raise
            raise CameraError(f"{self.name}: {self._playback_problem(exc)}") from None
        try:
            intrinsics = self._configure(pipe, profile, playback)
        except Exception as exc:
            self._stop_pipe(pipe)
            self._playback = None
            if playback and isinstance(exc, RuntimeError) and not isinstance(exc, CameraError):
                raise CameraError(
                    f"{self.name}: the RealSense SDK cannot play it: {_first_line(exc)}"
                ) from None
            raise
        self._pipe = pipe
        self.frames_read = 0
        log.info(
            "realsense started",
            serial=self.serial,
            playback=str(self.playback_file) if playback else None,
            preset=None if playback else self.preset,
            depth_scale=self._depth_scale,
            fx=intrinsics.fx,
        )

    def _configure(self, pipe: Any, profile: Any, playback: bool) -> Intrinsics:
        """Set up the started pipeline: the device's options (live only: a recording's are read-only
        and keep the preset and depth units it was made with), depth scale and intrinsics, and the
        warm-up frames; a playback reads every recorded frame in order, as fast as they are read."""
        rs = self._rs
        device = profile.get_device()
        if playback:
            # Every recorded frame, in order, as fast as they are read (real time drops frames).
            self._playback = device.as_playback()
            self._playback.set_real_time(False)
        sensor = device.first_depth_sensor()
        # A recording's options are read-only: it keeps the preset and depth units it was made with.
        if not playback and sensor.supports(rs.option.visual_preset):
            sensor.set_option(rs.option.visual_preset, float(getattr(rs.rs400_visual_preset, self.preset)))
        if not playback and self.depth_units_m is not None and sensor.supports(rs.option.depth_units):
            sensor.set_option(rs.option.depth_units, self.depth_units_m)
        self._depth_scale = float(sensor.get_depth_scale())
        intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        intrinsics = Intrinsics(
            width=int(intr.width),
            height=int(intr.height),
            fx=float(intr.fx),
            fy=float(intr.fy),
            cx=float(intr.ppx),
            cy=float(intr.ppy),
        )
        self._intrinsics = intrinsics
        if playback:
            self.width, self.height = intrinsics.width, intrinsics.height
        else:
            for _ in range(self.warmup_frames):
                pipe.wait_for_frames(5000)
        return intrinsics

    def _playback_problem(self, exc: RuntimeError) -> str:
        """Why the SDK would not play the recording: what the file holds, or the SDK's own reason."""
        rs, path = self._rs, str(self.playback_file)
        ctx = rs.context()
        try:
            device = ctx.load_device(path)
        except RuntimeError as load_exc:
            return f"the RealSense SDK cannot read it: {_first_line(load_exc)}"
        try:
            streams = sorted(
                {str(p.stream_name()) for s in device.query_sensors() for p in s.get_stream_profiles()}
            )
        except RuntimeError:
            streams = []
        finally:
            try:
                ctx.unload_device(path)
            except RuntimeError as unload_exc:  # nothing to release then
                log.debug("realsense unload failed", file=path, error=str(unload_exc))
        if not streams:
            return "the recording is empty: it holds no streams"
        if "Depth" not in streams:
            return f"the recording has no depth stream (it holds {', '.join(streams)})"
        return f"the RealSense SDK cannot play it: {_first_line(exc)}"

    def _wait_frames(self, timeout_ms: int) -> Any:
        if self._playback is None:
            return self._pipe.wait_for_frames(timeout_ms)
        rs = self._rs
        deadline = self._clock() + timeout_ms / 1000.0
        while True:
            left_ms = max(1, round((deadline - self._clock()) * 1000))
            ok, frames = self._pipe.try_wait_for_frames(min(PLAYBACK_POLL_MS, left_ms))
            if ok:
                return frames
            if self._playback.current_status() == rs.playback_status.stopped:
                ok, frames = self._pipe.try_wait_for_frames(PLAYBACK_POLL_MS)  # one still on its way
                if ok:
                    return frames
                n = self.frames_read
                raise RecordingEnded(
                    f"{self.name}: the recording ended after {n} depth frame{'' if n == 1 else 's'}", n
                )
            if self._clock() >= deadline:
                raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")

    def _frame_blocking(self, timeout_ms: int) -> tuple[NDArray[np.float32], float]:
        if self._pipe is None:
            self._start_blocking()
        frames = self._wait_frames(timeout_ms)
        depth = frames.get_depth_frame()
        if not depth:
            raise RuntimeError("frameset has no depth frame")
        self.frames_read += 1
        raw = np.asanyarray(depth.get_data())
        if raw.shape != (self.height, self.width):
            raise CameraError(
                f"{self.name}: depth frame is {raw.shape[1]}×{raw.shape[0]}, "
                f"expected {self.width}×{self.height}"
            )
        return (raw.astype(np.float32) * np.float32(self._depth_scale)), float(depth.get_timestamp()) / 1000.0

    @staticmethod
    def _stop_pipe(pipe: Any) -> None:
        try:
            pipe.stop()
        except Exception as exc:  # stopping a pipeline whose camera vanished raises too; nothing to do
            log.debug("realsense stop failed", error=str(exc))

    def _reset_blocking(self) -> None:
        if self._pipe is not None:
            self._stop_pipe(self._pipe)
            self._pipe = None
            self._playback = None

    # --- async surface ----------------------------------------------------------------------------

    async def _with_reconnects(self, fn: Callable[[], Any], what: str) -> Any:
        last: BaseException | None = None
        for attempt in range(self.reconnect_attempts + 1):
            if attempt:
                self.reconnects += 1
                log.warning("realsense reconnecting", serial=self.serial, attempt=attempt, error=str(last))
                await asyncio.to_thread(self._reset_blocking)
                await self._sleep(self.reconnect_delay_s)
            try:
                return await asyncio.to_thread(fn)
            except CameraError:
                raise
            except RuntimeError as exc:
                last = exc
        assert last is not None
        if _is_timeout(last):
            raise CameraTimeout(
                f"{self.name}: {what}: no frame after {self.reconnect_attempts} reconnects ({last})"
            )
        raise CameraError(f"{self.name}: {what} failed after {self.reconnect_attempts} reconnects ({last})")

    async def grab(self, average: int = 1, timeout_s: float = 2.0) -> DepthImage:
        """The per-pixel median of ``average`` frames; `CameraTimeout` if they do not arrive in time."""
        if average < 1:
            raise CameraError(f"{self.name}: average must be at least 1, got {average}")
        deadline = self._clock() + timeout_s
        frames: list[NDArray[np.float32]] = []
        stamp = 0.0
        failures = 0
        last = ""
        while len(frames) < average:
            left_s = deadline - self._clock()
            if left_s <= 0:
                raise CameraTimeout(
                    f"{self.name}: {len(frames)} of {average} frames within {timeout_s:g} s"
                    + (f" (last error: {last})" if last else "")
                )
            wait_ms = max(1, round(min(left_s, self.frame_timeout_s) * 1000))
            try:
                depth_m, stamp = await asyncio.to_thread(self._frame_blocking, wait_ms)
            except CameraError:
                raise
            except RuntimeError as exc:
                if self.playback_file is not None:  # a file does not come back by restarting it
                    if _is_timeout(exc):
                        raise CameraTimeout(f"{self.name}: no frame from the recording ({exc})") from None
                    raise CameraError(f"{self.name}: reading the recording failed ({exc})") from None
                failures += 1
                last = str(exc)
                if failures > self.reconnect_attempts:
                    if _is_timeout(exc):
                        raise CameraTimeout(f"{self.name}: no frame within {timeout_s:g} s ({exc})") from None
                    raise CameraError(
                        f"{self.name}: camera lost after {self.reconnect_attempts} reconnects ({exc})"
                    ) from None
                self.reconnects += 1
                log.warning("realsense reconnecting", serial=self.serial, attempt=failures, error=str(exc))
                await asyncio.to_thread(self._reset_blocking)
                await self._sleep(self.reconnect_delay_s)
                frames.clear()  # the rig must be still across one median: start the set again
                continue
            frames.append(depth_m)
        depth = frames[0] if average == 1 else median_depth(frames)
        return DepthImage(depth_m=depth, intrinsics=self.intrinsics, timestamp=stamp, frames_averaged=average)

    async def aclose(self) -> None:
        await asyncio.to_thread(self._reset_blocking)


async def open_realsense(**options: Any) -> RealSenseCamera:
    """Open a RealSense camera; options as `RealSenseCamera`'s keyword arguments."""
    return await RealSenseCamera(**options).open()
