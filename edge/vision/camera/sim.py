"""The simulated depth camera of the simulated station: it renders what is on the belt right now.

Each `grab` ray-casts the scene currently at the station (`scene()`) from where the camera really
is (`true_angle_deg()`: the rail's mechanical position plus the rig's angle error, which the
recorded pose does not know), with the D435i's noise and dropouts (`edge.vision.sim`).  Like the
real camera it takes time: one frame period per frame averaged.  Faults for the station's tests
and demos: `fail_for` (the camera delivers nothing: every grab times out) and `corrupt_next` (one
frame arrives as garbage).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import numpy as np

from edge.clock import Clock, hold_time
from edge.vision.camera.base import CameraError, CameraTimeout, DepthCamera, DepthImage
from edge.vision.capture import D435I_640x480, Intrinsics
from edge.vision.sim import PreparedScene, render_view


class SimDepthCamera:
    """A `DepthCamera` over the simulator (see the module docstring)."""

    def __init__(
        self,
        scene: Callable[[], PreparedScene | None],
        true_angle_deg: Callable[[], float],
        *,
        clock: Clock,
        seed: int = 0,
        frame_period_s: float = 1 / 30,
        intrinsics: Intrinsics = D435I_640x480,
    ) -> None:
        self._scene = scene
        self._true_angle = true_angle_deg
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._frame_period_s = frame_period_s
        self._intrinsics = intrinsics
        self._dead_until_s = -1.0
        self._corrupt = 0
        self._closed = False
        self.grabs = 0

    def __repr__(self) -> str:
        return f"<SimDepthCamera grabs={self.grabs}{' closed' if self._closed else ''}>"

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def fail_for(self, seconds: float) -> None:
        """Deliver no frames for ``seconds`` of station time (a USB link that dropped out)."""
        self._dead_until_s = self._clock.now() + seconds

    def corrupt_next(self, count: int = 1) -> None:
        """The next ``count`` frames arrive corrupt (NaN and garbage in the depth)."""
        self._corrupt += count

    async def grab(self, average: int = 1, timeout_s: float = 2.0) -> DepthImage:
        if self._closed:
            raise CameraError("simulated camera is closed")
        if average < 1:
            raise ValueError(f"average = {average} must be at least 1")
        if self._clock.now() < self._dead_until_s:
            await self._clock.sleep(timeout_s)
            raise CameraTimeout(f"simulated camera: no frame within {timeout_s:g} s")
        prepared = self._scene()
        if prepared is None:
            raise CameraError("simulated camera: no scene at the station to render")
        await self._clock.sleep(self._frame_period_s * average)
        angle = self._true_angle()
        with hold_time(self._clock):  # rendering is the simulator's cost, not the camera's time
            depths = [
                await asyncio.to_thread(lambda: render_view(prepared, angle, angle, self._rng).depth_m)
                for _ in range(average)
            ]
        depth = depths[0] if average == 1 else np.median(np.stack(depths), axis=0).astype(np.float32)
        self.grabs += 1
        if self._corrupt:
            self._corrupt -= 1
            depth = depth.copy()
            rows = depth.shape[0] // 3
            depth[rows : 2 * rows] = np.nan  # a torn transfer: a band of garbage
        return DepthImage(depth, self._intrinsics, self._clock.now(), average)

    async def aclose(self) -> None:
        self._closed = True


async def open_sim_camera(
    *,
    scene: Callable[[], PreparedScene | None] | None = None,
    clock: Clock | None = None,
    angle_deg: Callable[[], float] | None = None,
    true_angle_deg: Callable[[], float] | None = None,
    seed: int = 0,
    frame_period_s: float = 1 / 30,
) -> SimDepthCamera:
    """The ``sim`` entry of the camera registry: the simulated plant injects its ``scene`` and
    ``clock``; the camera renders from ``true_angle_deg`` (the rail plus the rig's angle error) or,
    without it, from the rail's reported ``angle_deg``."""
    if scene is None or clock is None:
        raise CameraError(
            'camera.driver = "sim" renders the simulated plant: give it the plant\'s scene and clock '
            "(edge run --sim does)"
        )
    angle = true_angle_deg if true_angle_deg is not None else angle_deg
    if angle is None:
        raise CameraError('camera.driver = "sim" needs the rail\'s angle (angle_deg or true_angle_deg)')
    return SimDepthCamera(scene, angle, clock=clock, seed=seed, frame_period_s=frame_period_s)


def sim_camera(camera: DepthCamera) -> SimDepthCamera:
    """The simulated camera behind ``camera``: the simulated plant's handle for its faults
    (`SimDepthCamera.fail_for`, `SimDepthCamera.corrupt_next`).  `CameraError` when it is a real one
    (only ``camera.driver = "sim"`` has one)."""
    if not isinstance(camera, SimDepthCamera):
        raise CameraError(
            'the simulated plant needs the simulated camera (camera.driver = "sim"), '
            f"not {type(camera).__name__}"
        )
    return camera
