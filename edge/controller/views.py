"""A bag's views: grabbing each one (re-grabbing after a timeout or a bad frame), its camera pose,
and keeping captures on disk.

The pose of a view is the rail's settled encoder angle plus the calibrated offset for its nominal
angle; the views are levelled about the rail axis height those poses give at the configured angles.
"""

from __future__ import annotations

import asyncio
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from edge.config import RigSection
from edge.controller import sequencer as sq
from edge.controller.config import CycleSection
from edge.controller.disk import MB, FreeMb, free_mb, keeping_floor_mb
from edge.controller.pictures import PICTURES_DIR, PictureKeeper
from edge.errors import CaptureError, EdgeError
from edge.log import get_logger
from edge.motion.rig import RailAxis
from edge.results import BagResult, ReasonCode
from edge.vision.camera.base import CameraError, CameraTimeout, DepthCamera, DepthImage
from edge.vision.capture import Capture, CaptureFrame, Intrinsics, write_capture
from edge.vision.frames import validate_frame
from edge.vision.pipeline import rail_axis_height_m
from edge.vision.pose import Mat4, rig_camera_to_world

log = get_logger("station")

Timed = Callable[[str, float], None]
"""Told what the station waited for and since when (``time.perf_counter``), for the cycle report."""


def frame_name(angle_deg: float) -> str:
    """The depth image's file name in a capture (``depth_-60.png``, ``depth_0.png``, ``depth_60.png``)."""
    return f"depth_{angle_deg:+.0f}.png".replace("+", "")


def camera_pose(rig: RigSection, encoder_deg: float, nominal_deg: float) -> Mat4:
    """The recorded pose: the rail's settled encoder angle plus its calibrated offset."""
    return rig_camera_to_world(encoder_deg + rig.offset_for(nominal_deg), rig.radius_m, rig.axis_height_m)


def nominal_axis_height_m(rig: RigSection) -> float:
    """The rail axis height the views are levelled about, from the rig's poses at the configured
    angles (what `measure_capture` finds from the recorded poses of the same capture)."""
    poses = [camera_pose(rig, a, a) for a in rig.angles_deg]
    return rail_axis_height_m(poses, rig.axis_height_m)


def _untimed(what: str, t0: float) -> None:
    pass


class ViewCapture:
    """Grabs views with the rig's camera, as the cycle and the maintenance capture need them."""

    def __init__(
        self,
        camera: DepthCamera,
        rail: RailAxis,
        rig: RigSection,
        cycle: CycleSection,
        *,
        timed: Timed = _untimed,
        on_bad_frame: Callable[[], None] = lambda: None,
        journal_min_free_mb: float = 0.0,
        free: FreeMb = free_mb,
    ) -> None:
        self.camera = camera
        self.rail = rail
        self.rig = rig
        self.cycle = cycle
        self.timed = timed
        self.on_bad_frame = on_bad_frame
        self.journal_min_free_mb, self.free = journal_min_free_mb, free
        self.axis_height_m = nominal_axis_height_m(rig)
        self.pictures: PictureKeeper | None = None  # made at the first bag's `retain`

    def __repr__(self) -> str:
        return f"<ViewCapture retries={self.cycle.capture_retries} average={self.cycle.capture_average}>"

    @property
    def intrinsics(self) -> Intrinsics:
        return self.camera.intrinsics

    async def grab_frame(self, angle_deg: float, *, timed: bool = False) -> tuple[CaptureFrame, DepthImage]:
        """One view at nominal ``angle_deg`` where the rail stands now; raises `CameraError`.

        ``timed``: the grab counts as waiting on the camera in the cycle's report."""
        t0 = time.perf_counter()
        try:
            img = await self.camera.grab(self.cycle.capture_average, self.cycle.camera_timeout_s)
        finally:
            if timed:
                self.timed("grab", t0)
        pose = camera_pose(self.rig, self.rail.position_deg, angle_deg)
        frame = CaptureFrame(angle_deg, img.depth_m, pose, img.timestamp, name=frame_name(angle_deg))
        return frame, img

    async def grab_view(
        self, angle_deg: float, *, latched: Callable[[], bool]
    ) -> tuple[CaptureFrame, Intrinsics] | sq.StepFailed:
        """A valid view at ``angle_deg``, re-grabbed up to ``capture_retries`` times, or why not
        (``latched``: whether an interlock fault is latched now)."""
        failure: sq.StepFailed | None = None
        for attempt in range(self.cycle.capture_retries + 1):
            if not self.rail.ready_for_capture:
                return sq.StepFailed(
                    ReasonCode.MOTION_FAULT,
                    f"rail not in position for the {angle_deg:g} deg view",
                    can_park=not latched(),
                )
            try:
                frame, img = await self.grab_frame(angle_deg, timed=True)
                validate_frame(frame, img.intrinsics)
            except (CameraError, CaptureError) as exc:
                context = f"view at {angle_deg:g} deg: "
                failure = sq.step_failed(exc, latched=latched(), can_park=True, context=context)
                self._log_failed(exc, angle_deg, attempt)
                continue
            return frame, img.intrinsics
        assert failure is not None
        return failure

    def _log_failed(self, exc: Exception, angle_deg: float, attempt: int) -> None:
        if isinstance(exc, CameraTimeout):
            event = "capture_timeout"
        elif isinstance(exc, CameraError):
            event = "capture_failed"
        else:
            event = "bad_frame"
            self.on_bad_frame()
        log.warning(event, angle_deg=angle_deg, attempt=attempt + 1, error=str(exc))

    async def retain(
        self, capture: Capture, state_dir: Path, *, measured_ok: bool, result: BagResult | None = None
    ) -> None:
        """Keep the newest captures (and the newest rejected ones) under ``state_dir``, as configured,
        and the bag's picture (``result``: the measurement's) in the background (`PictureKeeper`)."""
        room = Room(keeping_floor_mb(self.cycle, self.journal_min_free_mb), self.free)
        previews = self.cycle.depth_previews
        await keep_capture(
            capture, state_dir / "captures", self.cycle.keep_captures, previews=previews, room=room
        )
        if not measured_ok:
            keep = self.cycle.keep_rejected_captures
            await keep_capture(capture, state_dir / "captures-rejected", keep, previews=previews, room=room)
        if result is not None and capture.path is not None:
            if self.pictures is None or self.pictures.root != state_dir / PICTURES_DIR:
                self.pictures = PictureKeeper(
                    self.cycle,
                    state_dir / PICTURES_DIR,
                    free_mb=self.free,
                    journal_min_free_mb=self.journal_min_free_mb,
                )
            self.pictures.keep(
                capture, result, capture.path.name, f"{capture.path.name}  {capture.capture_id}"
            )


@dataclass(frozen=True)
class Room:
    """The free space a kept capture must leave (`edge.controller.disk.keeping_floor_mb`), and how
    free space is measured."""

    floor_mb: float = 0.0
    free: FreeMb = free_mb

    def refusal(self, directory: Path, need_mb: float) -> str | None:
        """Why writing ``need_mb`` under ``directory`` would cross the floor, or None."""
        free = self.free(directory)
        if free - need_mb >= self.floor_mb:
            return None
        return (
            f"the file system is nearly full: {free:.1f} MB free, a capture needs up to {need_mb:.1f} MB "
            f"and keeping stops {self.floor_mb:g} MB above empty"
        )


def capture_size_mb(capture: Capture, previews: bool) -> float:
    """An upper bound of what the capture takes on disk: its 16-bit depth images uncompressed, and
    the colour images and 8-bit RGB previews."""
    total = 4096  # the manifest
    for fr in capture.frames:
        pixels = int(fr.depth_m.size)
        total += pixels * 2 + (pixels * 3 if previews else 0)
        if fr.color is not None:
            total += int(fr.color.size)
    return total / MB


async def keep_capture(
    capture: Capture, root: Path, keep: int, *, previews: bool = False, room: Room | None = None
) -> None:
    """Write ``capture`` under ``root`` and delete all but the newest ``keep`` there (in a thread:
    the PNGs, the listing and the deletes are disk work the event loop must not wait for); with
    ``previews``, each depth PNG gets its false-colour companion.  Best effort: not written (logged
    ``capture_not_kept`` with the path and the reason) when it would leave less than ``room``'s
    floor free or the write fails; a capture written part-way is removed."""
    if keep <= 0:
        return
    assert capture.path is not None
    directory = root / capture.path.name
    try:
        why = await asyncio.to_thread(_write_and_prune, capture, directory, keep, previews, room or Room())
    except (OSError, EdgeError) as exc:  # a full disk must not cost the result
        why = str(exc)
        await asyncio.to_thread(shutil.rmtree, directory, True)
    if why is not None:
        log.warning("capture_not_kept", path=str(directory), reason=why)


def _write_and_prune(capture: Capture, directory: Path, keep: int, previews: bool, room: Room) -> str | None:
    from edge.vision.snapshot import write_depth_preview

    why = room.refusal(directory.parent, capture_size_mb(capture, previews))
    if why is not None:
        return why
    write_capture(directory, capture)
    if previews:
        for fr in capture.frames:
            write_depth_preview(directory / (fr.name or frame_name(fr.angle_deg)), fr.depth_m)
    for p in sorted(p for p in directory.parent.iterdir() if p.is_dir())[:-keep]:
        shutil.rmtree(p, ignore_errors=True)
    return None


__all__ = [
    "Room",
    "ViewCapture",
    "camera_pose",
    "capture_size_mb",
    "frame_name",
    "keep_capture",
    "nominal_axis_height_m",
]
