"""Depth cameras: the interface (`base`), the simulated D435i (`sim`), RealSense (`realsense`), and
recorded captures played back (`replay`).

Drivers are chosen by name from `edge.vision.camera.config.CAMERA_DRIVERS` and imported only when
opened, so a laptop without pyrealsense2 runs the simulated station; `open_configured_camera` is how
the controller gets the camera ``[camera]`` names.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from edge.registry import load
from edge.vision.camera.base import CameraError, DepthCamera
from edge.vision.camera.config import CAMERA_DRIVERS, CameraSection


async def open_camera(name: str, **options: Any) -> DepthCamera:
    """Open the camera driver called ``name`` with its options."""
    spec = CAMERA_DRIVERS.get(name)
    if spec is None:
        raise CameraError(f"unknown camera driver {name!r} (known: {', '.join(sorted(CAMERA_DRIVERS))})")
    camera: DepthCamera = await load(spec.opener)(**options)
    return camera


def camera_options(cfg: CameraSection, *, angle_deg: Callable[[], float]) -> dict[str, Any]:
    """The driver's keyword options from ``[camera]`` (``angle_deg``: where the rail is now)."""
    return cfg.driver_options(angle_deg=angle_deg)


async def open_configured_camera(
    cfg: CameraSection, *, angle_deg: Callable[[], float], **extra: Any
) -> DepthCamera:
    """Open the camera ``[camera] driver`` names (``extra``: injected parts, e.g. a fake ``rs``, or
    the simulated plant's ``scene`` and ``clock`` for ``sim``; they win over the config's options)."""
    return await open_camera(cfg.driver, **{**camera_options(cfg, angle_deg=angle_deg), **extra})
