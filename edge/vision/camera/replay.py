"""A `DepthCamera` that plays back recorded captures (edge-capture/1), view by view.

Each `grab` returns the view of the current capture nearest to where the rail is now; once every
view of a capture has been served the next capture is current, so a directory of recorded bags
drives the whole station - motion, PLC handshake, journal, OPC UA - as the camera would.  The poses
come from the station's own rig config, as with the real camera: replay on the rig config the
captures were recorded with.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

from edge.errors import CaptureError
from edge.log import get_logger
from edge.vision.camera.base import CameraError, DepthImage
from edge.vision.capture import Capture, Intrinsics, read_capture

log = get_logger("vision.camera.replay")


def find_captures(root: Path) -> list[Path]:
    """``root`` itself if it is a capture, else the captures directly inside it, in name order."""
    if not root.is_dir():
        raise CameraError(f"camera.replay.captures {str(root)!r}: not a directory")
    if (root / "capture.json").is_file():
        return [root]
    found = sorted(p for p in root.iterdir() if (p / "capture.json").is_file())
    if not found:
        raise CameraError(
            f"camera.replay.captures {str(root)!r}: no edge-capture/1 directory (capture.json) in it"
        )
    return found


class ReplayCamera:
    """See the module docstring."""

    def __init__(
        self,
        captures: list[Path],
        angle_deg: Callable[[], float],
        *,
        loop: bool = True,
        max_angle_gap_deg: float = 2.0,
        frame_period_s: float = 1 / 30,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        if not captures:
            raise CameraError("replay camera: no captures to play")
        self._paths = captures
        self._angle = angle_deg
        self._loop = loop
        self._gap = max_angle_gap_deg
        self._frame_period_s = frame_period_s
        self._sleep = sleep
        self._index = 0
        self._current: Capture | None = None
        self._served: set[int] = set()
        self._closed = False
        self.played = 0  # captures fully served
        self._current = self._load(0)

    def __repr__(self) -> str:
        return f"<ReplayCamera {self._index + 1}/{len(self._paths)} played={self.played}>"

    def _load(self, index: int) -> Capture:
        path = self._paths[index]
        try:
            cap = read_capture(path)
        except CaptureError as exc:
            raise CameraError(f"replay camera: {exc}") from None
        if self._current is not None and cap.intrinsics != self._current.intrinsics:
            raise CameraError(
                f"replay camera: {path} has other intrinsics than the captures before it; "
                "replay captures from one camera at a time"
            )
        return cap

    @property
    def intrinsics(self) -> Intrinsics:
        assert self._current is not None
        return self._current.intrinsics

    async def grab(self, average: int = 1, timeout_s: float = 2.0) -> DepthImage:
        if self._closed:
            raise CameraError("replay camera is closed")
        if average < 1:
            raise ValueError(f"average = {average} must be at least 1")
        cap = self._current
        assert cap is not None
        angle = self._angle()
        best = min(range(len(cap.frames)), key=lambda i: abs(cap.frames[i].angle_deg - angle))
        frame = cap.frames[best]
        if abs(frame.angle_deg - angle) > self._gap:
            have = ", ".join(f"{f.angle_deg:g}" for f in cap.frames)
            raise CameraError(
                f"replay capture {self._paths[self._index]} has no view within {self._gap:g} deg of "
                f"the rail at {angle:.1f} deg (views at {have} deg)"
            )
        await self._sleep(self._frame_period_s * average)
        self._served.add(best)
        image = DepthImage(frame.depth_m.copy(), cap.intrinsics, time.monotonic(), 1)
        if len(self._served) == len(cap.frames):
            self._next()
        return image

    def _next(self) -> None:
        self.played += 1
        self._served.clear()
        nxt = self._index + 1
        if nxt == len(self._paths):
            if not self._loop:
                self._closed = True
                log.info("replay_finished", captures=len(self._paths))
                return
            nxt = 0
        self._index = nxt
        self._current = self._load(nxt)
        log.info("replay_next_capture", capture=str(self._paths[nxt]), played=self.played)

    async def aclose(self) -> None:
        self._closed = True


async def open_replay(
    *,
    captures: str | Path,
    angle_deg: Callable[[], float],
    loop: bool = True,
    max_angle_gap_deg: float = 2.0,
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
) -> ReplayCamera:
    if not str(captures):
        raise CameraError('camera.replay.captures is empty: give a capture directory for driver "replay"')
    paths = await asyncio.to_thread(find_captures, Path(captures))
    cam = await asyncio.to_thread(
        ReplayCamera, paths, angle_deg, loop=loop, max_angle_gap_deg=max_angle_gap_deg, sleep=sleep
    )
    log.info("replay_camera_open", captures=len(paths), first=str(paths[0]))
    return cam
