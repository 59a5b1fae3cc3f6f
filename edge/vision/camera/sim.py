"""The simulated depth camera of the simulated station: it renders what is on the belt right now.

Each `grab` ray-casts the scene currently at the station (`scene()`) from where the camera really
is (`true_angle_deg()`: the rail's mechanical position plus the rig's angle error, which the
recorded pose does not know), with the D435i's noise and dropouts (`edge.vision.sim`).  Like the
real camera it takes time: one frame period per frame averaged.  Faults for the station's tests
and demos: `fail_for` (the camera delivers nothing: every grab times out) and `corrupt_next` (one
frame arrives as garbage).

Where it ray-casts is its `Renderer`: a thread of the caller (`ThreadRenderer`, the default) or a
process of its own (`ProcessRenderer`, the simulated station's: Open3D holds the GIL through each
cast, ~30 ms for a view here, which in the station's process stalls its event loop as no real
camera does).  Both draw the noise from the camera's own generator, so they render the same frames.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import multiprocessing
import os
from collections.abc import Callable
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from edge.clock import Clock, hold_time
from edge.vision.camera.base import CameraError, CameraTimeout, DepthCamera, DepthImage
from edge.vision.capture import D435I_640x480, Intrinsics
from edge.vision.sim import PreparedScene, SceneSpec, prepare_scene, render_view
from edge.workers import ignore_interrupts, interrupts_ignored

Depth = NDArray[np.float32]


class Renderer(Protocol):
    """Renders a scene's depth from an angle, drawing its noise from ``rng`` (returned advanced)."""

    async def render(
        self, prepared: PreparedScene, angle_deg: float, rng: np.random.Generator
    ) -> tuple[Depth, np.random.Generator]: ...

    async def aclose(self) -> None: ...


class ThreadRenderer:
    """Ray-casts in a thread of this process."""

    async def render(
        self, prepared: PreparedScene, angle_deg: float, rng: np.random.Generator
    ) -> tuple[Depth, np.random.Generator]:
        depth = await asyncio.to_thread(lambda: render_view(prepared, angle_deg, angle_deg, rng).depth_m)
        return depth, rng

    async def aclose(self) -> None:
        pass


_held: PreparedScene | None = None  # in the render process: the scene it ray-casts


def _init_render_process(parent_pid: int, nice: int, idle: bool) -> None:
    import signal
    import sys

    if sys.platform.startswith("linux"):  # the render process ends with the station, even a killed one
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:
        os._exit(3)
    ignore_interrupts()  # Ctrl-C: the station stops this process (edge.workers)
    with contextlib.suppress(OSError):
        os.nice(nice)
    if idle:  # SCHED_IDLE: the station's loop takes the CPU from it at once
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def _ready() -> bool:
    return True


def _render_in_process(
    spec: SceneSpec | None, angle_deg: float, rng: np.random.Generator
) -> tuple[Depth, np.random.Generator]:
    """Build ``spec``'s scene if one is given (a new bag), then render the scene held."""
    global _held
    if spec is not None:
        _held = prepare_scene(spec)
    if _held is None:
        raise CameraError("simulated camera: the render process holds no scene")
    return render_view(_held, angle_deg, angle_deg, rng).depth_m, rng


class ProcessRenderer:
    """Ray-casts in a process of its own (spawned by `start`, or by the first render), which keeps
    the scene of the current bag: a new bag's spec crosses once, the noise generator every frame."""

    def __init__(self, nice: int = 10, *, idle: bool = False) -> None:
        self._nice, self._idle = nice, idle
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._holds: PreparedScene | None = None  # the scene the process has built

    def start(self) -> None:
        """Spawn the process now (its imports then overlap the station's start)."""
        if self._pool is None:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=1,
                mp_context=multiprocessing.get_context("spawn"),  # the station runs threads and a loop
                initializer=_init_render_process,
                initargs=(os.getpid(), self._nice, self._idle),
            )
            with interrupts_ignored():
                self._pool.submit(_ready)  # the process spawns now, and imports Open3D

    async def render(
        self, prepared: PreparedScene, angle_deg: float, rng: np.random.Generator
    ) -> tuple[Depth, np.random.Generator]:
        self.start()
        assert self._pool is not None
        spec = None if prepared is self._holds else prepared.spec
        job = asyncio.get_running_loop().run_in_executor(self._pool, _render_in_process, spec, angle_deg, rng)
        try:
            depth, rng = await job
        except concurrent.futures.BrokenExecutor as exc:
            self._pool, self._holds = None, None
            raise CameraError(f"simulated camera: the render process died ({exc})") from exc
        self._holds = prepared
        return depth, rng

    async def aclose(self) -> None:
        pool, self._pool, self._holds = self._pool, None, None
        if pool is not None:
            await asyncio.to_thread(pool.shutdown, wait=True, cancel_futures=True)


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
        renderer: Renderer | None = None,
    ) -> None:
        self._scene = scene
        self._renderer: Renderer = renderer if renderer is not None else ThreadRenderer()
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
        depths = []
        with hold_time(self._clock):  # rendering is the simulator's cost, not the camera's time
            for _ in range(average):
                depth, self._rng = await self._renderer.render(prepared, angle, self._rng)
                depths.append(depth)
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
        await self._renderer.aclose()


async def open_sim_camera(
    *,
    scene: Callable[[], PreparedScene | None] | None = None,
    clock: Clock | None = None,
    angle_deg: Callable[[], float] | None = None,
    true_angle_deg: Callable[[], float] | None = None,
    seed: int = 0,
    frame_period_s: float = 1 / 30,
    renderer: Renderer | None = None,
) -> SimDepthCamera:
    """The ``sim`` entry of the camera registry: the simulated plant injects its ``scene`` and
    ``clock`` (and its ``renderer``); the camera renders from ``true_angle_deg`` (the rail plus the
    rig's angle error) or, without it, from the rail's reported ``angle_deg``."""
    if scene is None or clock is None:
        raise CameraError(
            'camera.driver = "sim" renders the simulated plant: give it the plant\'s scene and clock '
            "(edge run --sim does)"
        )
    angle = true_angle_deg if true_angle_deg is not None else angle_deg
    if angle is None:
        raise CameraError('camera.driver = "sim" needs the rail\'s angle (angle_deg or true_angle_deg)')
    return SimDepthCamera(
        scene, angle, clock=clock, seed=seed, frame_period_s=frame_period_s, renderer=renderer
    )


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
