"""The one assembly (`edge.controller.assembly`): the simulated station is the hardware path with
``sim`` drivers, calibration included; what it opened is closed in reverse; one stop handling."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from gpiozero.pins.mock import MockFactory

from edge.calibration.store import save_calibration
from edge.clock import VirtualClock
from edge.config import StationConfig
from edge.controller.assembly import HardwarePlant, StopSignals, assemble
from edge.controller.sim_station import SimulatedStation
from edge.errors import ConfigError
from edge.motion.drivers import open_rig
from edge.motion.rig import Rig
from edge.motion.sim import SimAxisDriver, sim_drive
from edge.packml import MoveKind
from edge.safety import build_supervisor
from edge.safety.signals import SignalTable
from edge.vision.camera.base import CameraError
from edge.vision.camera.replay import ReplayCamera
from edge.vision.camera.sim import SimDepthCamera, sim_camera

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(120)]


def _sim(tmp_path: Path) -> SimulatedStation:
    return SimulatedStation(
        StationConfig(), bags=None, time_scale=0.0, state_dir=tmp_path, measure_worker="thread"
    )


async def test_the_simulated_station_uses_the_sim_driver_of_every_room_and_its_calibration(
    tmp_path: Path,
) -> None:
    save_calibration(tmp_path, "scale", {"factors": {"length": 1.02, "width": 0.98, "height": 1.01}})
    sim = _sim(tmp_path)
    assert (sim.cfg.motion.driver, sim.cfg.camera.driver, sim.cfg.gpio.pin_factory) == ("sim", "sim", "mock")
    station = await sim.assemble()
    try:
        assert isinstance(station.rig.rail.driver, SimAxisDriver)
        assert isinstance(station.camera, SimDepthCamera)
        assert station.cfg.vision.scale.length == pytest.approx(1.02)  # folded in, as on hardware
        assert sim.cfg.vision.scale.length == pytest.approx(1.0)  # the plant's own config is untouched
    finally:
        await sim.aclose()
    assert not station.rig.rail.driver.energised  # type: ignore[attr-defined]


async def test_a_part_that_fails_closes_what_opened_before_it(tmp_path: Path) -> None:
    pins = MockFactory()
    cfg = StationConfig.model_validate(
        {
            "station": {"state_dir": str(tmp_path / "state")},
            # The e-stop and guard contacts are [safety] inputs here, so [gpio] does not claim them.
            "gpio": {"pin_factory": "mock", "estop_aux": {"enabled": False}, "guard": {"enabled": False}},
            "safety": {
                "estop_healthy": {"source": "gpio", "pin": 27},
                "guard_closed": {"source": "gpio", "pin": 22},
            },
            "camera": {"driver": "sim"},  # without the simulated plant's scene and clock
            "motion": {"driver": "sim"},
            "cycle": {"measure_worker": "thread"},
        }
    )
    plant = HardwarePlant(VirtualClock(), pin_factory=pins)
    with pytest.raises(CameraError, match=r'camera\.driver = "sim" renders the simulated plant'):
        async with assemble(cfg, plant):
            pytest.fail("the assembly should not have been entered")
    # The supervisor gave back its pins and the rig was closed: the same pins can be claimed again.
    sup = build_supervisor(cfg.safety, clock=plant.clock, signals=SignalTable(), pin_factory=pins)
    sup.close()
    pins.close()


async def test_the_plants_handles_name_the_real_part_they_were_given(tmp_path: Path) -> None:
    cfg = StationConfig.model_validate({"motion": {"driver": "sim"}})
    rig: Rig = await open_rig(cfg.motion, clock=VirtualClock(), gate=_Open())
    try:
        assert sim_drive(rig.rail) is rig.rail.driver
    finally:
        await rig.aclose()
        await rig.aclose()  # a second close is a no-op (the station and the assembly both close it)
    replay = ReplayCamera.__new__(ReplayCamera)
    with pytest.raises(CameraError, match=r'simulated camera \(camera.driver = "sim"\), not ReplayCamera'):
        sim_camera(replay)


async def test_sim_drive_refuses_a_real_drive() -> None:
    class Axis:
        name = "rail"
        driver = object()

    with pytest.raises(
        ConfigError, match=r"rail: the simulated plant needs the simulated drive .*not object"
    ):
        sim_drive(Axis())  # type: ignore[arg-type]


async def test_stop_signals_end_the_wait_and_raise_what_failed() -> None:
    class Failing:
        failed = asyncio.Event()

    stop = StopSignals()

    async def boom() -> None:
        raise RuntimeError("the line broke")

    with pytest.raises(RuntimeError, match="the line broke"):
        await stop.until_stopped(Failing(), asyncio.ensure_future(boom()))  # type: ignore[arg-type]
    stop.request()
    await stop.until_stopped(Failing())  # type: ignore[arg-type]
    assert not stop.by_signal


class _Open:
    """A motion gate that always allows (no safety inputs in these tests)."""

    def require_start(self, axis: str, kind: MoveKind) -> None:
        return None

    def require_continue(self, axis: str, kind: MoveKind) -> None:
        return None
