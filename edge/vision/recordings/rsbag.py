"""A RealSense recording, played back by pyrealsense2 through the rig's own camera driver.

pyrealsense2 2.59 records a rosbag2 ``.db3``; older RealSense Viewers wrote a ROS1 ``.bag``, which the
SDK still plays.  Either is opened by `edge.vision.camera.realsense` in playback mode, so the view is
what the rig would have measured: the same per-pixel median of ``ReadOptions.frames`` frames, the
recording's own intrinsics and depth units.  The SDK plays it in a child process: its known crashes
and hangs on stopping a playback (see `edge.vision.recordings.isolated`) are then an error naming the
file, not the end of the importer.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from edge.vision.camera.base import CameraError, DepthImage
from edge.vision.camera.realsense import RecordingEnded, import_pyrealsense2, open_realsense
from edge.vision.recordings.base import ReadOptions, RecordedView, RecordingError
from edge.vision.recordings.isolated import run_isolated

KINDS = {".db3": "rosbag2 .db3", ".bag": "ROS1 .bag"}
# Read as fast as the SDK decodes; these only bound a recording the SDK stops delivering.
FRAME_TIMEOUT_S = 10.0
GRAB_TIMEOUT_S = 120.0
# A recording shorter than asked for is counted by playing it through, and then played again for
# what it holds.  The SDK's non-real-time playback now and then drops a frame on the way (seen as a
# missing middle frame of a ROS1 .bag, in about one play of four), so a short recording is counted
# over COUNT_PLAYS plays and the most frames any play gave is what it holds; a later play that drops
# one is played again.
COUNT_PLAYS = 3
MAX_PLAYS = 8
# The SDK plays the recording in a child process (`isolated`): a crash there is an error, not ours.
# A read takes seconds; this bounds one whose SDK hangs (a stop that never returns).
READ_TIMEOUT_S = 300.0
SDK = "RealSense SDK"


def read_realsense_view(path: Path, options: ReadOptions) -> RecordedView:
    """The per-pixel median of ``options.frames`` depth frames of a RealSense recording.

    A recording with fewer frames gives the median of all it has (the view's notes say so); one with
    no depth frame, no depth stream, or that the SDK cannot open is a `RecordingError` naming the file.
    """
    if options.frames < 1:
        raise RecordingError(f"{path}: frames must be at least 1, got {options.frames}")
    if path.stat().st_size == 0:
        raise RecordingError(f"{path}: the file is empty (0 bytes)")
    _sdk(path)  # a missing SDK is said here, before a child is started for nothing
    return run_isolated(read_in_this_process, (path, options.frames), path, SDK, READ_TIMEOUT_S)


def _sdk(path: Path) -> Any:
    try:
        return import_pyrealsense2()
    except CameraError:
        raise RecordingError(
            f"{path}: reading a RealSense recording needs pyrealsense2: pip install 'edge-bagdim[realsense]'"
        ) from None


def read_in_this_process(path: Path, frames: int) -> RecordedView:
    """`read_realsense_view`'s work, in the calling process (it runs in the reader's child)."""
    rs = _sdk(path)
    try:
        return asyncio.run(_read(path, frames, rs))
    except RecordingError:
        raise
    except CameraError as exc:  # the driver's messages already begin with the file's name
        raise RecordingError(str(exc)) from None


async def _grab(path: Path, frames: int, rs: Any) -> tuple[DepthImage, float]:
    camera = await open_realsense(rs=rs, playback_file=path, frame_timeout_s=FRAME_TIMEOUT_S)
    try:
        image = await camera.grab(average=frames, timeout_s=GRAB_TIMEOUT_S)
    finally:
        await camera.aclose()
    return image, camera.depth_scale_m


async def _read(path: Path, wanted: int, rs: Any) -> RecordedView:
    take = wanted
    counts: list[int] = []
    for _ in range(MAX_PLAYS):
        try:
            image, scale = await _grab(path, take, rs)
            break
        except RecordingEnded as end:
            counts.append(end.frames)
            if max(counts) == 0:
                raise RecordingError(f"{path}: the recording holds no depth frame") from None
            take = wanted if len(counts) < COUNT_PLAYS else max(counts)
    else:
        raise RecordingError(f"{path}: the recording gave fewer frames each time it was played")
    version = getattr(rs, "__version__", "")
    notes = [
        f"RealSense {KINDS.get(path.suffix.lower(), 'recording')} played back by pyrealsense2"
        + (f" {version}" if version else ""),
        f"depth scale {scale:g} m per unit",
        f"per-pixel median of {take} frame{'' if take == 1 else 's'}",
    ]
    if take < wanted:
        notes.append(f"the recording holds only {take} depth frame{'' if take == 1 else 's'}, not {wanted}")
    return RecordedView(
        depth_m=image.depth_m,
        intrinsics=image.intrinsics,
        source=str(path),
        timestamp=image.timestamp,
        frames_averaged=image.frames_averaged,
        notes=tuple(notes),
    )
