"""One contract, every camera back-end: sim, replay and realsense (on the fake pyrealsense2), each
opened through the registry by the name ``[camera] driver`` says, as the controller opens it."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from edge.clock import VirtualClock
from edge.vision.camera import open_configured_camera
from edge.vision.camera.base import CameraError, DepthCamera
from edge.vision.camera.config import CAMERA_DRIVERS, CameraSection
from edge.vision.camera.sim import SimDepthCamera
from edge.vision.sim import prepare_scene, random_scene
from tests.vision.camera.fake_rs import FakeClock, FakeRealSense, scene_frames

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]

FIXTURE = Path(__file__).parents[2] / "fixtures" / "capture-320"


@dataclass
class Backend:
    section: dict[str, Any]  # the [camera] table
    parts: dict[str, Any]  # what the caller injects (fakes, the simulated plant)


async def _no_sleep(seconds: float) -> None:
    return None


def _sim() -> Backend:
    rng = np.random.default_rng(5)
    spec = replace(random_scene(rng, cut=False, max_angle_error_deg=0.0), radius_m=0.75, axis_height_m=0.0)
    prepared = prepare_scene(spec)
    return Backend({"driver": "sim"}, {"scene": lambda: prepared, "clock": VirtualClock(), "seed": 2})


def _replay() -> Backend:
    return Backend({"driver": "replay", "replay": {"captures": str(FIXTURE)}}, {"sleep": _no_sleep})


def _realsense() -> Backend:
    rs, clock = FakeRealSense(script=list(scene_frames(12, np.random.default_rng(1)))), FakeClock()
    rs.clock = clock
    return Backend(
        {"driver": "realsense", "realsense": {"warmup_frames": 0}},
        {"rs": rs, "clock": clock, "sleep": clock.sleep},
    )


BACKENDS: dict[str, Callable[[], Backend]] = {"sim": _sim, "replay": _replay, "realsense": _realsense}


def test_every_registered_driver_is_in_the_contract() -> None:
    assert set(BACKENDS) == set(CAMERA_DRIVERS)


@pytest.fixture(params=sorted(BACKENDS))
async def camera(request: pytest.FixtureRequest) -> AsyncIterator[DepthCamera]:
    backend = BACKENDS[request.param]()
    cfg = CameraSection.model_validate(backend.section)
    cam = await open_configured_camera(cfg, angle_deg=lambda: 0.0, **backend.parts)
    yield cam
    await cam.aclose()


async def test_a_grab_is_one_depth_image_in_metres_the_size_of_the_intrinsics(camera: DepthCamera) -> None:
    img = await camera.grab()
    i = camera.intrinsics
    assert img.intrinsics == i
    assert img.depth_m.shape == (i.height, i.width) and img.depth_m.dtype == np.float32
    valid = img.depth_m[img.depth_m > 0]
    assert valid.size > 0.3 * img.depth_m.size  # most of the view sees the belt or the bag
    assert np.isfinite(valid).all() and 0.1 < float(np.median(valid)) < 3.0
    assert img.frames_averaged == 1


async def test_an_averaged_grab_says_how_many_frames_it_holds(camera: DepthCamera) -> None:
    img = await camera.grab(average=3)
    assert 1 <= img.frames_averaged <= 3


async def test_grabs_can_be_repeated_and_time_does_not_run_backwards(camera: DepthCamera) -> None:
    stamps = [(await camera.grab()).timestamp for _ in range(3)]
    assert stamps == sorted(stamps)


async def test_an_average_below_one_is_refused(camera: DepthCamera) -> None:
    with pytest.raises((ValueError, CameraError), match="average"):
        await camera.grab(average=0)


async def test_aclose_is_always_safe_to_call_again(camera: DepthCamera) -> None:
    await camera.grab()
    await camera.aclose()
    await camera.aclose()


async def test_the_simulated_camera_needs_the_simulated_plant() -> None:
    cfg = CameraSection.model_validate({"driver": "sim"})
    with pytest.raises(CameraError, match=r'camera.driver = "sim" renders the simulated plant'):
        await open_configured_camera(cfg, angle_deg=lambda: 0.0)


async def test_sim_renders_from_the_true_angle_when_the_plant_gives_one() -> None:
    backend = _sim()
    seen: list[str] = []

    def true_angle() -> float:
        seen.append("true")
        return 0.0

    cfg = CameraSection.model_validate(backend.section)
    cam = await open_configured_camera(
        cfg, angle_deg=lambda: 45.0, true_angle_deg=true_angle, **backend.parts
    )
    await cam.grab()
    assert seen == ["true"]
    assert isinstance(cam, SimDepthCamera)  # the very camera the simulated station runs
    await cam.aclose()
