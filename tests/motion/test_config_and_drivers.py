"""[motion] config validation and driver selection by name."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import pytest

from edge.clock import MonotonicClock, VirtualClock
from edge.config import config_from_dict
from edge.errors import ConfigError
from edge.motion.config import MotionSection
from edge.motion.drivers import clock_for, open_rig
from tests.motion.helpers import ScriptedGate


@pytest.mark.parametrize(
    ("motion", "fragment"),
    [
        (
            {"driver": "servo"},
            "motion.driver = 'servo' : Input should be 'sim', 'gpio-stepper' or 'plc-axis'",
        ),
        (
            {"rail": {"speed_deg_s": 0}},
            "motion.rail.speed_deg_s = 0 : Input should be greater than 0 (unit: deg/s)",
        ),
        (
            {"rail": {"speed_deg_s": "fast"}},
            "motion.rail.speed_deg_s = 'fast' : Input should be a valid number",
        ),
        ({"rail": {"soft_max_deg": 200}}, "(allowed: [-180, 180])"),
        (
            {"rail": {"soft_min_deg": 10, "soft_max_deg": -10}},
            "soft_min_deg 10 deg must be below soft_max_deg -10 deg",
        ),
        (
            {"rail": {"park_deg": 95, "soft_max_deg": 90}},
            "park_deg 95.0 is outside the soft limits -90.0..90.0",
        ),
        ({"rail": {"home_direction": 0}}, "motion.rail.home_direction = 0"),
        ({"rail": {"settle_s": -0.1}}, "(unit: s) (allowed: [0, 10])"),
        (
            {"rail": {"timeout_factor": 0.5}},
            "motion.rail.timeout_factor = 0.5 : Input should be greater than or equal to 1",
        ),
        ({"rail": {"bypass_limits": True}}, "motion.rail.bypass_limits is not a known key"),
        (
            {"lift": {"enabled": True, "soft_min_mm": 100, "soft_max_mm": 50}},
            "soft_min_mm 100 mm must be below soft_max_mm 50 mm",
        ),
        (
            {"driver": "gpio-stepper", "lift": {"enabled": True}},
            "the gpio-stepper driver drives the rail only",
        ),
        ({"gpio_stepper": {"microsteps": 3}}, "motion.gpio_stepper.microsteps = 3"),
        (
            {"plc_axis": {"port": 70000}},
            "motion.plc_axis.port = 70000 : Input should be less than or equal to 65535",
        ),
        (
            {"sim": {"time_scale": -1}},
            "motion.sim.time_scale = -1 : Input should be greater than or equal to 0",
        ),
    ],
)
def test_bad_motion_config_names_the_key_and_the_problem(motion: dict[str, object], fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_from_dict({"motion": motion})
    assert fragment in str(info.value)


def test_defaults_are_the_documented_ones() -> None:
    m = MotionSection()
    assert (m.driver, m.rail.soft_min_deg, m.rail.soft_max_deg) == ("sim", -90.0, 90.0)
    assert m.gpio_stepper.steps_per_deg == pytest.approx(88.89, abs=0.01)
    assert not m.lift.enabled


def test_clock_follows_the_sim_time_scale() -> None:
    assert isinstance(clock_for(MotionSection()), MonotonicClock)  # sim at real time
    fast = clock_for(MotionSection(sim={"time_scale": 0}))  # type: ignore[arg-type]
    assert isinstance(fast, VirtualClock) and fast.time_scale == 0
    assert isinstance(clock_for(MotionSection(driver="plc-axis", sim={"time_scale": 0})), MonotonicClock)  # type: ignore[arg-type]


def test_sim_rig_with_a_lift_runs_both_axes_in_virtual_time() -> None:
    async def scenario() -> None:
        clock = VirtualClock()
        cfg = config_from_dict({"motion": {"lift": {"enabled": True}}}).motion
        rig = await open_rig(cfg, clock=clock, gate=ScriptedGate())
        assert rig.lift is not None and rig.lift.unit == "mm"
        await asyncio.gather(rig.rail.home(), rig.lift.home())
        assert rig.homed
        await asyncio.gather(rig.rail.move_to(60.0), rig.lift.move_to(200.0))
        assert rig.rail.position_deg == pytest.approx(60.0, abs=0.2)
        assert rig.lift.position_mm == pytest.approx(200.0, abs=0.5)
        with pytest.raises(Exception, match=r"lift target 301 mm is outside the soft limits 0..300 mm"):
            await rig.lift.move_to(301)
        await rig.aclose()

    asyncio.run(scenario())


def test_the_sim_driver_imports_no_hardware_library() -> None:
    code = (
        "import asyncio, sys\n"
        "from edge.clock import VirtualClock\n"
        "from edge.config import config_from_dict\n"
        "from edge.motion.drivers import open_rig\n"
        "from edge.safety.supervisor import SafetySupervisor\n"
        "rig = asyncio.run(open_rig(config_from_dict({}).motion, clock=VirtualClock(), "
        "gate=SafetySupervisor({}, clock=VirtualClock())))\n"
        "print(sorted(m for m in ('gpiozero', 'pymodbus') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]"
