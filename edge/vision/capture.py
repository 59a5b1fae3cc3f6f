"""The `edge-capture/1` format: a directory with `capture.json` and one 16-bit depth PNG per frame.

Reader and writer live together so they cannot drift.  The reader checks everything a measurement
relies on and raises `CaptureError` naming the file and what is wrong; see docs/capture-format.md.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.errors import CaptureError
from edge.vision.pose import Mat4, rigid_problem

FORMAT = "edge-capture/1"
MANIFEST = "capture.json"

#: What a capture may hold, checked from its manifest and the images' headers before any image is
#: decoded: a rig takes at most 9 views, and a 9-view 1280×960 capture is ~45 MB as float depth.
MAX_FRAMES = 32
MAX_MANIFEST_BYTES = 1 << 20
MAX_IMAGE_SIDE_PX = 4096
MAX_CAPTURE_BYTES = 256 << 20  # decoded: float32 depth and RGB colour, every frame
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the (rectified) depth stream."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def as_dict(self) -> dict[str, float | int]:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }


D435I_640x480 = Intrinsics(width=640, height=480, fx=384.0, fy=384.0, cx=319.5, cy=239.5)


@dataclass
class CaptureFrame:
    """One depth view: camera Z in metres (0 = no data), the nominal rail angle and, if known, the pose."""

    angle_deg: float
    depth_m: NDArray[np.float32]
    camera_to_world: Mat4 | None = None
    timestamp: float | None = None
    color: NDArray[np.uint8] | None = None
    name: str = ""


@dataclass
class Capture:
    """A multi-view capture of one bag."""

    intrinsics: Intrinsics
    frames: list[CaptureFrame]
    depth_scale: float = 0.001
    path: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def capture_id(self) -> str:
        return self.path.name if self.path is not None else "capture"


def _num(value: Any, where: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CaptureError(f"{where} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise CaptureError(f"{where} must be positive, got {value!r}")
    return float(value)


def parse_intrinsics(raw: Any, src: str) -> Intrinsics:
    """Intrinsics from a JSON object; RealSense's ``ppx``/``ppy`` are accepted for ``cx``/``cy``.

    Raises `CaptureError` naming ``src`` and the key that is wrong.
    """
    if not isinstance(raw, dict):
        raise CaptureError(f"{src}: 'intrinsics' must be an object, got {type(raw).__name__}")
    raw = dict(raw)
    for ours, theirs in (("cx", "ppx"), ("cy", "ppy")):
        if ours not in raw and theirs in raw:
            raw[ours] = raw[theirs]
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in raw]
    if missing:
        raise CaptureError(f"{src}: intrinsics is missing {', '.join(missing)}")
    w, h = raw["width"], raw["height"]
    for k, v in (("width", w), ("height", h)):
        if isinstance(v, bool) or not isinstance(v, int) or not 16 <= v <= 4096:
            raise CaptureError(f"{src}: intrinsics.{k} must be an integer 16..4096, got {v!r}")
    return Intrinsics(
        width=int(w),
        height=int(h),
        fx=_num(raw["fx"], f"{src}: intrinsics.fx", positive=True),
        fy=_num(raw["fy"], f"{src}: intrinsics.fy", positive=True),
        cx=_num(raw["cx"], f"{src}: intrinsics.cx"),
        cy=_num(raw["cy"], f"{src}: intrinsics.cy"),
    )


def png_size(path: Path) -> tuple[int, int, int]:
    """(width, height, file bytes) of a PNG from its header, without decoding it.

    Raises `CaptureError` naming the file when it is missing, not a PNG, or larger than any image a
    capture may hold (`MAX_IMAGE_SIDE_PX`): a small file can declare a huge image."""
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(24)
    except FileNotFoundError:
        raise CaptureError(f"{path}: image not found") from None
    except OSError as exc:
        raise CaptureError(f"{path}: cannot read image ({exc.strerror})") from None
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise CaptureError(f"{path}: not a readable PNG (corrupt or another format)")
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if not (1 <= width <= MAX_IMAGE_SIDE_PX and 1 <= height <= MAX_IMAGE_SIDE_PX):
        raise CaptureError(
            f"{path}: image is {width}×{height}; a capture's images are at most "
            f"{MAX_IMAGE_SIDE_PX}×{MAX_IMAGE_SIDE_PX}"
        )
    # Deflate cannot grow 16-bit pixels much: a file far larger than its pixels is not a depth image.
    if size > 2 * width * height * 4 + (1 << 20):
        raise CaptureError(f"{path}: {size} bytes is far more than a {width}×{height} image needs")
    return width, height, size


def decode_depth_png(path: Path, intr: Intrinsics) -> NDArray[np.uint16]:
    """A 16-bit single-channel depth PNG of the intrinsics' size, as integer units.

    Raises `CaptureError` naming the file and what is wrong with it.
    """
    if not path.is_file():
        raise CaptureError(f"{path}: depth image not found")
    if path.stat().st_size == 0:
        raise CaptureError(f"{path}: depth image is empty")
    width, height, _ = png_size(path)
    if (height, width) != (intr.height, intr.width):
        raise CaptureError(f"{path}: depth is {width}×{height}, intrinsics say {intr.width}×{intr.height}")
    data = np.fromfile(path, dtype=np.uint8)
    if data.size == 0:
        raise CaptureError(f"{path}: depth image is empty")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: not a readable PNG (corrupt or another format)")
    if img.ndim != 2:
        raise CaptureError(f"{path}: depth must be single-channel, got {img.shape[2]} channels")
    if img.dtype != np.uint16:
        raise CaptureError(f"{path}: depth must be 16-bit, got {img.dtype.itemsize * 8}-bit")
    if img.shape != (intr.height, intr.width):
        raise CaptureError(
            f"{path}: depth is {img.shape[1]}×{img.shape[0]}, intrinsics say {intr.width}×{intr.height}"
        )
    return np.asarray(img, dtype=np.uint16)


def _read_depth_png(path: Path, intr: Intrinsics, depth_scale: float) -> NDArray[np.float32]:
    return (decode_depth_png(path, intr).astype(np.float32) * np.float32(depth_scale)).astype(np.float32)


def _parse_pose(raw: Any, where: str) -> Mat4:
    try:
        m = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: camera_to_world must be a 4×4 array of numbers") from None
    problem = rigid_problem(m)
    if problem:
        raise CaptureError(f"{where}: camera_to_world {problem}")
    return m


@dataclass(frozen=True)
class _FrameEntry:
    """One frame of a manifest, checked, its images not yet decoded."""

    angle_deg: float
    depth: str
    pose: Mat4 | None
    timestamp: float | None
    color: str | None
    decoded_bytes: int

    @property
    def camera_to_world(self) -> Mat4 | None:
        """The frame's recorded pose (as `CaptureFrame` has it), known before its images are decoded."""
        return self.pose


def _load_manifest(d: Path) -> tuple[Path, dict[str, Any]]:
    if not d.exists():
        raise CaptureError(f"{d}: capture directory not found")
    if not d.is_dir():
        raise CaptureError(f"{d}: not a directory")
    manifest = d / MANIFEST
    if not manifest.is_file():
        raise CaptureError(f"{manifest}: missing (an edge-capture/1 directory needs capture.json)")
    if manifest.stat().st_size > MAX_MANIFEST_BYTES:
        raise CaptureError(
            f"{manifest}: {manifest.stat().st_size} bytes; a manifest is at most {MAX_MANIFEST_BYTES} bytes"
        )
    try:
        doc = json.loads(manifest.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise CaptureError(f"{manifest}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise CaptureError(
            f"{manifest}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None
    if not isinstance(doc, dict):
        raise CaptureError(f"{manifest}: top level must be an object")
    fmt = doc.get("format")
    if fmt != FORMAT:
        raise CaptureError(f"{manifest}: unknown format {fmt!r} (this reader understands {FORMAT!r})")
    return manifest, doc


def _image_name(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value or Path(value).is_absolute() or ".." in Path(value).parts:
        raise CaptureError(f"{where} must be a relative file name inside the capture, got {value!r}")
    return value


def _frame_entry(fr: Any, where: str, d: Path, intr: Intrinsics, seen_angles: set[float]) -> _FrameEntry:
    """A manifest frame checked, and its images' headers read: nothing is decoded yet."""
    if not isinstance(fr, dict):
        raise CaptureError(f"{where} must be an object")
    angle = _num(fr.get("angle_deg"), f"{where}.angle_deg")
    if not -90.0 <= angle <= 90.0:
        raise CaptureError(f"{where}.angle_deg {angle} is outside -90..90")
    if angle in seen_angles:
        raise CaptureError(f"{where}.angle_deg {angle} appears twice")
    seen_angles.add(angle)
    name = _image_name(fr.get("depth"), f"{where}.depth")
    if not (d / name).is_file():
        raise CaptureError(f"{d / name}: depth image not found")
    if (d / name).stat().st_size:  # an empty file is named when it is decoded
        width, height, _ = png_size(d / name)
        if (height, width) != (intr.height, intr.width):
            raise CaptureError(
                f"{d / name}: depth is {width}×{height}, intrinsics say {intr.width}×{intr.height}"
            )
    decoded = intr.width * intr.height * 4
    color = fr.get("color") if isinstance(fr.get("color"), str) else None
    if color is not None:
        cw, ch, _ = png_size(d / _image_name(color, f"{where}.color"))
        decoded += cw * ch * 3
    pose = _parse_pose(fr["camera_to_world"], where) if fr.get("camera_to_world") is not None else None
    ts = fr.get("timestamp")
    timestamp = _num(ts, f"{where}.timestamp") if ts is not None else None
    return _FrameEntry(angle, name, pose, timestamp, color, decoded)


@dataclass(frozen=True)
class CaptureManifest:
    """A capture directory checked against its limits (`open_capture`), its images not decoded:
    `frames` decodes them one at a time, `load` all of them."""

    path: Path
    intrinsics: Intrinsics
    depth_scale: float
    entries: tuple[_FrameEntry, ...]
    extra: dict[str, Any]

    @property
    def capture_id(self) -> str:
        return self.path.name

    def frames(self) -> Iterator[CaptureFrame]:
        """Each frame, decoded when it is asked for: a caller that lets go of one before asking for the
        next holds one frame's images at a time."""
        for e in self.entries:
            yield _decode_frame(self.path, e, self.intrinsics, self.depth_scale)

    def load(self) -> Capture:
        return Capture(self.intrinsics, list(self.frames()), self.depth_scale, self.path, dict(self.extra))


def open_capture(directory: str | Path) -> CaptureManifest:
    """Check a capture directory without decoding its images: the manifest, every frame entry and
    every image's header, against the limits (`MAX_FRAMES`, `MAX_IMAGE_SIDE_PX`, `MAX_CAPTURE_BYTES`).
    A capture that would not fit is refused before it takes any memory."""
    d = Path(directory)
    manifest, doc = _load_manifest(d)
    intr = parse_intrinsics(doc.get("intrinsics"), str(manifest))
    depth_scale = _num(doc.get("depth_scale", 0.001), f"{manifest}: depth_scale", positive=True)
    frames_raw = doc.get("frames")
    if not isinstance(frames_raw, list) or not frames_raw:
        raise CaptureError(f"{manifest}: 'frames' must be a non-empty list")
    if len(frames_raw) > MAX_FRAMES:
        raise CaptureError(
            f"{manifest}: lists {len(frames_raw)} frames; a capture holds at most {MAX_FRAMES} "
            f"(a rig takes at most 9 views)"
        )
    seen: set[float] = set()
    entries = [_frame_entry(fr, f"{manifest}: frames[{i}]", d, intr, seen) for i, fr in enumerate(frames_raw)]
    total = sum(e.decoded_bytes for e in entries)
    if total > MAX_CAPTURE_BYTES:
        raise CaptureError(
            f"{manifest}: its {len(entries)} frames of {intr.width}×{intr.height} would take "
            f"{total / 2**20:.0f} MiB decoded; a capture is at most {MAX_CAPTURE_BYTES / 2**20:.0f} MiB"
        )
    extra = {k: v for k, v in doc.items() if k not in ("format", "intrinsics", "depth_scale", "frames")}
    return CaptureManifest(d, intr, depth_scale, tuple(entries), extra)


def read_capture(directory: str | Path) -> Capture:
    """Read and validate a capture directory: `open_capture`, then every frame decoded."""
    return open_capture(directory).load()


def _decode_frame(d: Path, e: _FrameEntry, intr: Intrinsics, depth_scale: float) -> CaptureFrame:
    depth = _read_depth_png(d / e.depth, intr, depth_scale)
    color = None
    if e.color is not None:
        cimg = cv2.imread(str(d / e.color), cv2.IMREAD_COLOR)
        if cimg is None:
            raise CaptureError(f"{d / e.color}: colour image missing or unreadable")
        color = np.ascontiguousarray(cimg[:, :, ::-1]).astype(np.uint8)
    return CaptureFrame(e.angle_deg, depth, e.pose, e.timestamp, color, e.depth)


def depth_to_png_units(depth_m: NDArray[np.floating], depth_scale: float) -> NDArray[np.uint16]:
    """Quantise metres to the PNG's integer units (0 stays no-data; out-of-range saturates)."""
    units = np.rint(np.nan_to_num(depth_m, nan=0.0) / depth_scale)
    return np.clip(units, 0, 65535).astype(np.uint16)


def write_capture(directory: str | Path, capture: Capture) -> Path:
    """Write ``capture`` as an edge-capture/1 directory (created if needed); returns the directory."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    frames_doc: list[dict[str, Any]] = []
    for fr in capture.frames:
        name = fr.name or f"depth_{fr.angle_deg:+.0f}.png".replace("+", "")
        if not cv2.imwrite(str(d / name), depth_to_png_units(fr.depth_m, capture.depth_scale)):
            raise CaptureError(f"{d / name}: could not write depth image")
        entry: dict[str, Any] = {"angle_deg": fr.angle_deg, "depth": name}
        if fr.camera_to_world is not None:
            entry["camera_to_world"] = np.asarray(fr.camera_to_world).round(9).tolist()
        if fr.timestamp is not None:
            entry["timestamp"] = fr.timestamp
        if fr.color is not None:
            cname = name.replace("depth", "color")
            if cname == name:
                cname = "color_" + name
            cv2.imwrite(str(d / cname), np.ascontiguousarray(fr.color[:, :, ::-1]))
            entry["color"] = cname
        frames_doc.append(entry)
    doc = {
        "format": FORMAT,
        "intrinsics": capture.intrinsics.as_dict(),
        "depth_scale": capture.depth_scale,
        "frames": frames_doc,
        **capture.extra,
    }
    (d / MANIFEST).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return d
