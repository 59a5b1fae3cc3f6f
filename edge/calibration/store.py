"""Calibration files: one timestamped JSON per run in ``<state_dir>/calibration/``; the newest wins.

A run never overwrites an earlier file (names carry a UTC timestamp down to the microsecond, plus a
counter if two runs collide), so the history of a station's calibration is always on disk.  Writes go
through a temporary file and a rename, so a crash leaves either the old or the new file, never half.
"""

from __future__ import annotations

import json
import os
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import structlog

from edge.errors import CalibrationError

log = structlog.get_logger(component="calibration.store")

Kind = Literal["plane", "scale", "rig"]
KINDS: tuple[Kind, ...] = ("plane", "scale", "rig")
FORMAT = "edge-calibration/1"
_NAME = re.compile(r"^(plane|scale|rig)-(\d{8}T\d{12}Z)(?:-(\d+))?\.json$")


def calibration_dir(state_dir: str | Path) -> Path:
    return Path(state_dir) / "calibration"


def _stamp(now: datetime) -> str:
    return now.astimezone(UTC).strftime("%Y%m%dT%H%M%S%fZ")


def save_calibration(
    state_dir: str | Path, kind: Kind, result: dict[str, Any], *, now: datetime | None = None
) -> Path:
    """Write a new calibration file and return its path (the PNG report goes beside it, same stem)."""
    d = calibration_dir(state_dir)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CalibrationError(f"{d}: cannot create the calibration directory ({exc.strerror})") from None
    when = now or datetime.now(UTC)
    stem = f"{kind}-{_stamp(when)}"
    path = d / f"{stem}.json"
    n = 1
    while path.exists():
        path = d / f"{stem}-{n}.json"
        n += 1
    doc = {"format": FORMAT, "kind": kind, "created": when.astimezone(UTC).isoformat(), **result}
    tmp = path.with_suffix(".json.tmp")
    try:
        tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot write the calibration file ({exc.strerror})") from None
    log.info("calibration saved", kind=kind, path=str(path))
    return path


def calibration_files(state_dir: str | Path, kind: Kind) -> list[Path]:
    """Every calibration file of ``kind``, oldest first."""
    d = calibration_dir(state_dir)
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m and m.group(1) == kind:
            found.append((m.group(2), int(m.group(3) or 0), p))
    return [p for _, _, p in sorted(found)]


def load_calibration_file(path: Path, kind: Kind) -> dict[str, Any]:
    """Read and check one calibration file."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read calibration file ({exc})") from None
    except json.JSONDecodeError as exc:
        raise CalibrationError(
            f"{path}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("kind") != kind:
        raise CalibrationError(f"{path}: not an {FORMAT} {kind} calibration file")
    return doc


def latest_calibration(state_dir: str | Path, kind: Kind) -> dict[str, Any] | None:
    """The newest calibration of ``kind`` (with its ``path``), or None when there is none."""
    files = calibration_files(state_dir, kind)
    if not files:
        return None
    doc = load_calibration_file(files[-1], kind)
    doc["path"] = str(files[-1])
    return doc


def calibration_updates(state_dir: str | Path) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """The newest rig, plane and scale calibrations as new values for config keys, by section
    (``{"rig": {...}, "vision": {...}}``), with the files they came from (none: no calibration).

    Calibration measures the rig radius, axis height and angle offsets; the belt plane coefficients
    (used when ``vision.belt_plane = "calibrated"``); and ``vision.scale``.
    """
    updates: dict[str, dict[str, Any]] = {}
    applied: list[str] = []
    rig = latest_calibration(state_dir, "rig")
    if rig is not None:
        updates.setdefault("rig", {}).update(
            radius_m=rig["radius_m"],
            axis_height_m=rig["axis_height_m"],
            angle_offsets_deg=rig["angle_offsets_deg"],
        )
        applied.append(rig["path"])
    plane = latest_calibration(state_dir, "plane")
    if plane is not None:
        updates.setdefault("vision", {})["belt_plane_coeffs"] = plane["coeffs"]
        applied.append(plane["path"])
    scale = latest_calibration(state_dir, "scale")
    if scale is not None:
        updates.setdefault("vision", {})["scale"] = scale["factors"]
        applied.append(scale["path"])
    return updates, applied
