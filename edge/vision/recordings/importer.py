"""`edge capture import`: recordings in, one `edge-capture/1` capture out.

Each source is one view.  Its pose is, in order of preference: given (``poses``), the station's rig
model at a given rail angle (``angles``: the capture then records no pose and is measured with the
station's ``[rig]``, as the station's own captures are), or, for a single view, built from the floor
it stands on (an empty-floor recording when given, else the view's own dominant plane).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge.log import get_logger
from edge.vision.capture import Capture, CaptureFrame, write_capture
from edge.vision.noise import CAPTURE_KEY
from edge.vision.pose import Mat4, rigid_problem
from edge.vision.recordings.base import ReadOptions, RecordedView, RecordingError, read_view
from edge.vision.recordings.station_frame import (
    StationCentre,
    depth_points,
    fit_floor,
    noise_mm_at_1m,
    pose_from_floor,
    rail_angle_deg,
)

log = get_logger("vision.recordings")

PRECISE_DEPTH_SCALE = 0.0001  # 0.1 mm PNG units: the import adds no quantisation of its own
MAX_PRECISE_DEPTH_M = 6.5


@dataclass
class ImportRequest:
    """What to import and how to place it."""

    sources: list[Path]
    out: Path
    options: ReadOptions = field(default_factory=ReadOptions)
    floor: Path | None = None
    poses: list[Mat4] | None = None
    angles_deg: list[float] | None = None
    centre: StationCentre = "object"


@dataclass(frozen=True)
class ImportResult:
    directory: Path
    capture: Capture
    provenance: dict[str, Any]


def read_poses_json(path: Path) -> list[Mat4]:
    """4×4 camera-to-world poses: one matrix, or a list of them (one per view)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordingError(f"{path}: pose file not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: not a JSON pose file ({exc})") from None
    if isinstance(doc, dict) and "camera_to_world" in doc:
        doc = doc["camera_to_world"]
    try:
        arr = np.asarray(doc, dtype=np.float64)
    except (TypeError, ValueError):
        raise RecordingError(f"{path}: poses must be 4×4 arrays of numbers") from None
    if arr.shape == (4, 4):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise RecordingError(f"{path}: expected a 4×4 pose or a list of them, got shape {arr.shape}")
    poses = []
    for i, m in enumerate(arr):
        problem = rigid_problem(m)
        if problem:
            raise RecordingError(f"{path}: pose {i}: camera_to_world {problem}")
        poses.append(m)
    return poses


def _check_views(views: list[RecordedView]) -> None:
    first = views[0]
    for v in views[1:]:
        if v.intrinsics != first.intrinsics:
            raise RecordingError(
                f"{v.source}: its intrinsics ({v.intrinsics.width}×{v.intrinsics.height}, "
                f"fx {v.intrinsics.fx:g}) differ from {first.source}'s "
                f"({first.intrinsics.width}×{first.intrinsics.height}, fx {first.intrinsics.fx:g}); "
                "one capture is one camera: give --intrinsics for every view"
            )


@dataclass
class _Placement:
    """Where the views go: a pose (or None: the rig model's) and a rail angle each, how it was found,
    and the capture's extra keys it adds."""

    poses: list[Mat4 | None]
    angles: list[float]
    how: dict[str, Any]
    extra: dict[str, float] = field(default_factory=dict)


def _place_by_floor(view: RecordedView, req: ImportRequest) -> _Placement:
    """One view placed by the floor: the empty-floor recording's, or the view's own dominant plane."""
    pts = depth_points(view.depth_m, view.intrinsics)
    if req.floor is not None:
        floor_view = read_view(req.floor, req.options)
        floor = fit_floor(depth_points(floor_view.depth_m, floor_view.intrinsics), where=str(req.floor))
        floor_src = f"the empty-floor recording {req.floor}"
    else:
        floor = fit_floor(pts, where=view.source)
        floor_src = "the view's own dominant plane"
    pose, floor, centre = pose_from_floor(floor, pts, view.intrinsics, req.centre)
    return _Placement(
        [pose],
        [round(rail_angle_deg(pose), 2)],
        {
            "pose": f"from the floor: {floor_src}",
            "floor_rms_mm": round(floor.rms_m * 1000.0, 2),  # of the floor around the station centre
            "camera_height_m": round(floor.d, 4),
            "station_centre": centre,
        },
        {CAPTURE_KEY: round(noise_mm_at_1m(pts, floor), 2)},
    )


def _placement(views: list[RecordedView], req: ImportRequest) -> _Placement:
    """The given poses, the given rail angles, or (one view) the floor; checked."""
    n = len(views)
    if req.poses is not None:
        if len(req.poses) != n:
            raise RecordingError(f"{len(req.poses)} pose(s) given for {n} view(s)")
        out = _Placement(list(req.poses), [round(rail_angle_deg(m), 2) for m in req.poses], {"pose": "given"})
    elif req.angles_deg is not None:
        if len(req.angles_deg) != n:
            raise RecordingError(f"{len(req.angles_deg)} rail angle(s) given for {n} view(s)")
        out = _Placement(
            [None] * n, list(req.angles_deg), {"pose": "the station's rig model at the given rail angles"}
        )
    elif n != 1:
        raise RecordingError(
            f"{n} views and no poses: several views need --pose (a JSON list of 4×4 matrices) "
            "or --angles (the station's rig model); a single view can be placed by its floor"
        )
    else:
        out = _place_by_floor(views[0], req)
    for a in out.angles:
        if not -90.0 <= a <= 90.0:
            raise RecordingError(
                f"a view's rail angle {a:g} deg is outside -90..90 (is the camera upside down?)"
            )
    if len(set(out.angles)) != n:
        same = ", ".join(f"{a:g}" for a in out.angles)
        raise RecordingError(f"two views have the same rail angle ({same})")
    return out


def import_capture(req: ImportRequest) -> ImportResult:
    """Read every source, place it, and write the capture to ``req.out``."""
    if not req.sources:
        raise RecordingError("nothing to import: give at least one recording")
    views = [read_view(p, req.options) for p in req.sources]
    _check_views(views)
    placed = _placement(views, req)
    far = max(float(v.depth_m.max()) for v in views)
    scale = PRECISE_DEPTH_SCALE if far < MAX_PRECISE_DEPTH_M else 0.001
    frames = [
        CaptureFrame(
            angle_deg=a,
            depth_m=v.depth_m,
            camera_to_world=pose,
            timestamp=v.timestamp,
            color=v.color,
            name=f"depth_{i}.png",
        )
        for i, (v, pose, a) in enumerate(zip(views, placed.poses, placed.angles, strict=True))
    ]
    provenance = {
        **placed.how,
        "views": [
            {"source": v.source, "frames_averaged": v.frames_averaged, "notes": list(v.notes)} for v in views
        ],
    }
    capture = Capture(
        views[0].intrinsics, frames, depth_scale=scale, extra={**placed.extra, "imported": provenance}
    )
    try:
        d = write_capture(req.out, capture)
    except OSError as exc:
        raise RecordingError(f"{req.out}: cannot write the capture ({exc})") from None
    log.info("capture_imported", directory=str(d), views=len(views), pose=placed.how["pose"])
    capture.path = d
    return ImportResult(d, capture, provenance)
