"""Depth cameras: the interface (`base`), the simulated D435i (`sim`), RealSense (`realsense`).

Drivers are chosen by name and imported only when opened, so a laptop without pyrealsense2 runs the
simulated station; `open_camera("realsense", serial=...)` is how the controller gets a camera.
"""

from __future__ import annotations

import importlib
from typing import Any

from edge.vision.camera.base import CameraError, DepthCamera

# name → "module:async opener"; each opener takes the driver's keyword options and returns it open.
DRIVERS: dict[str, str] = {
    "realsense": "edge.vision.camera.realsense:open_realsense",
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
