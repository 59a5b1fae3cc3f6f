"""The depth-camera interface every driver implements (gpiozero-style: drivers are peers)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from edge.errors import EdgeError
from edge.vision.capture import Intrinsics


class CameraError(EdgeError, RuntimeError):
    """The camera could not deliver a frame (disconnected, timed out, bad data)."""


class CameraTimeout(CameraError, TimeoutError):
    """No frame arrived within the timeout."""


@dataclass(frozen=True)
class DepthImage:
    """One depth image: camera Z in metres (0 = no data), with the stream's intrinsics."""

    depth_m: NDArray[np.float32]
    intrinsics: Intrinsics
    timestamp: float
    frames_averaged: int = 1


class DepthCamera(Protocol):
    """An open depth camera.  `grab` may be called repeatedly; `aclose` is always safe to call."""

    @property
    def intrinsics(self) -> Intrinsics: ...

    async def grab(self, average: int = 1, timeout_s: float = 2.0) -> DepthImage:
        """One depth image, the median of ``average`` frames taken while the rig is still."""
        ...

    async def aclose(self) -> None: ...
