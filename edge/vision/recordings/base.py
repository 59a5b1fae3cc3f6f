"""What every recording reader returns, the readers by file suffix, and the intrinsics file format."""

from __future__ import annotations

import importlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from edge.errors import CaptureError
from edge.vision.capture import Intrinsics, parse_intrinsics

#: Camera axes of a point cloud: OpenCV (x right, y down, z forward), OpenGL (x right, y up, z back,
#: as Open3D's and many viewers' exports), or "auto" (OpenGL when most points have z < 0).
CloudAxes = Literal["auto", "opencv", "opengl"]


class RecordingError(CaptureError):
    """A recording cannot be imported: missing, unreadable, or not what its suffix says."""


@dataclass(frozen=True)
class RecordedView:
    """One depth view read from a recording: camera Z in metres (0 = no data) and its intrinsics."""

    depth_m: NDArray[np.float32]
    intrinsics: Intrinsics
    source: str
    color: NDArray[np.uint8] | None = None  # H×W×3 RGB, for people (snapshots)
    timestamp: float | None = None
    frames_averaged: int = 1
    notes: tuple[str, ...] = ()  # how the reader got the view, for the capture's provenance


@dataclass(frozen=True)
class ReadOptions:
    """What a reader may need besides the file."""

    intrinsics: Intrinsics | None = None  # required for a depth PNG; a cloud estimates its own
    axes: CloudAxes = "auto"
    depth_scale: float | None = None  # metres per PNG unit; None: the intrinsics file's, else 0.001
    frames: int = 15  # RealSense: the per-pixel median of this many frames


class ViewReader(Protocol):
    def __call__(self, path: Path, options: ReadOptions) -> RecordedView: ...


# suffix → "module:function"; each reader takes (path, ReadOptions) and returns a RecordedView.
READERS: dict[str, str] = {
    ".ply": "edge.vision.recordings.cloud:read_cloud_view",
    ".pcd": "edge.vision.recordings.cloud:read_cloud_view",
    ".png": "edge.vision.recordings.depth_png:read_depth_png_view",
    ".db3": "edge.vision.recordings.rsbag:read_realsense_view",
    ".bag": "edge.vision.recordings.rsbag:read_realsense_view",
}


def read_view(path: str | Path, options: ReadOptions | None = None) -> RecordedView:
    """Read one view from ``path`` with the reader its suffix names."""
    p = Path(path)
    target = READERS.get(p.suffix.lower())
    if target is None:
        raise RecordingError(
            f"{p}: unknown recording type {p.suffix or '(no suffix)'!r} (known: {', '.join(sorted(READERS))})"
        )
    if not p.is_file():
        raise RecordingError(f"{p}: recording not found")
    module_name, _, attr = target.partition(":")
    reader: ViewReader = getattr(importlib.import_module(module_name), attr)
    return reader(p, options or ReadOptions())


def _number(raw: dict[str, Any], key: str, where: str, *, positive: bool = False) -> float:
    v = raw.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise RecordingError(f"{where}: {key} must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise RecordingError(f"{where}: {key} must be positive, got {v!r}")
    return float(v)


def read_intrinsics_json(path: str | Path) -> tuple[Intrinsics, float | None]:
    """Intrinsics (and, if present, ``depth_scale``) from a JSON file.

    Accepts this project's keys (width, height, fx, fy, cx, cy) and RealSense's (ppx, ppy for cx, cy),
    at the top level or under ``"intrinsics"`` (so a capture.json works too).
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordingError(f"{p}: intrinsics file not found") from None
    except UnicodeDecodeError:
        raise RecordingError(f"{p}: intrinsics file is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise RecordingError(
            f"{p}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None
    if not isinstance(doc, dict):
        raise RecordingError(f"{p}: intrinsics must be a JSON object")
    raw = doc.get("intrinsics", doc)
    if not isinstance(raw, dict):
        raise RecordingError(f"{p}: 'intrinsics' must be an object")
    try:
        intr = parse_intrinsics(raw, str(p))
    except CaptureError as exc:
        raise RecordingError(str(exc)) from None
    scale = doc.get("depth_scale")
    depth_scale = None if scale is None else _number(doc, "depth_scale", str(p), positive=True)
    return intr, depth_scale
