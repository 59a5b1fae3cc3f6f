"""Depth cameras: the interface (`base`), the simulated D435i (`sim`), RealSense (`realsense`), and
recorded captures played back (`replay`).

Drivers are chosen by name and imported only when opened, so a laptop without pyrealsense2 runs the
simulated station; `open_configured_camera` is how the controller gets the camera ``[camera]`` names.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from edge.vision.camera.base import CameraError, DepthCamera
from edge.vision.camera.config import CameraSection

# name → "module:async opener"; each opener takes the driver's keyword options and returns it open.
DRIVERS: dict[str, str] = {
    "realsense": "edge.vision.camera.realsense:open_realsense",
    "replay": "edge.vision.camera.replay:open_replay",
}


async def open_camera(name: str, **options: Any) -> DepthCamera:
    """Open the camera driver called ``name`` with its options."""
    target = DRIVERS.get(name)
    if target is None:
        raise CameraError(f"unknown camera driver {name!r} (known: {', '.join(sorted(DRIVERS))})")
    module_name, _, attr = target.partition(":")
    opener = getattr(importlib.import_module(module_name), attr)
    camera: DepthCamera = await opener(**options)
    return camera


def camera_options(cfg: CameraSection, *, angle_deg: Callable[[], float]) -> dict[str, Any]:
    """The driver's keyword options from ``[camera]`` (``angle_deg``: where the rail is now)."""
    if cfg.driver == "realsense":
        rs = cfg.realsense
        return {
            "serial": rs.serial or None,
            "preset": rs.preset,
            "depth_units_m": rs.depth_units_m,
            "warmup_frames": rs.warmup_frames,
            "frame_timeout_s": rs.frame_timeout_s,
            "reconnect_attempts": rs.reconnect_attempts,
            "reconnect_delay_s": rs.reconnect_delay_s,
        }
    rp = cfg.replay
    return {
        "captures": rp.captures,
        "angle_deg": angle_deg,
        "loop": rp.loop,
        "max_angle_gap_deg": rp.max_angle_gap_deg,
    }


async def open_configured_camera(
    cfg: CameraSection, *, angle_deg: Callable[[], float], **extra: Any
) -> DepthCamera:
    """Open the camera ``[camera] driver`` names (``extra``: injected parts, e.g. a fake ``rs``)."""
    return await open_camera(cfg.driver, **camera_options(cfg, angle_deg=angle_deg), **extra)
