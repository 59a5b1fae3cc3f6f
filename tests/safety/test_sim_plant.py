"""The simulated plant writes what the fieldbus would, under the configured signal names."""

from __future__ import annotations

import pytest

from edge.clock import VirtualClock
from edge.config import config_from_dict
from edge.safety import build_supervisor
from edge.safety.interlock import Permissive
from edge.safety.signals import SignalTable
from edge.safety.sim import SimulatedPlantIO


def test_plant_signals_follow_the_config_and_drive_the_permissives() -> None:
    clock = VirtualClock()
    cfg = config_from_dict(
        {
            "safety": {
                "conveyor_stopped": {"source": "signal", "signal": "plc.belt_stopped", "holds_when": True}
            }
        }
    ).safety
    signals = SignalTable()
    plant = SimulatedPlantIO(cfg, signals, clock=clock)
    sup = build_supervisor(cfg, clock=clock, signals=signals)
    plant.publish()
    assert signals.names() == ["io.estop_healthy", "io.guard_closed", "plc.belt_stopped", "plc.heartbeat"]
    snap = sup.snapshot()
    assert all(
        snap[p].holds for p in Permissive if p not in (Permissive.RIG_HOMED, Permissive.NO_LATCHED_FAULT)
    )
    plant.conveyor_running = True
    plant.guard_closed = False
    plant.publish()
    snap = sup.snapshot()
    assert snap[Permissive.CONVEYOR_STOPPED].detail == "signal plc.belt_stopped = False"
    assert not snap[Permissive.GUARD_CLOSED].holds


def test_a_dead_plc_and_a_dead_fieldbus_both_stop_holding() -> None:
    clock = VirtualClock()
    cfg = config_from_dict({}).safety
    signals = SignalTable()
    plant = SimulatedPlantIO(cfg, signals, clock=clock)
    sup = build_supervisor(cfg, clock=clock, signals=signals)
    plant.publish()
    plant.plc_alive = False
    for _ in range(12):
        clock.advance(0.1)
        plant.publish()
    assert sup.snapshot()[Permissive.PLC_HEARTBEAT_FRESH].detail.startswith(
        "heartbeat plc.heartbeat unchanged for 1."
    )
    plant.plc_alive = True
    plant.fieldbus_alive = False
    clock.advance(0.6)
    plant.publish()
    r = sup.snapshot()[Permissive.CONVEYOR_STOPPED]
    assert r.detail == "signal plc.conveyor_running is 0.60 s old (limit 0.5 s)" and not r.holds


def test_gpio_permissives_are_left_to_the_pins_and_bad_period_is_refused() -> None:
    clock = VirtualClock()
    cfg = config_from_dict({"safety": {"estop_healthy": {"source": "gpio", "pin": 24}}}).safety
    signals = SignalTable()
    SimulatedPlantIO(cfg, signals, clock=clock).publish()
    assert "io.estop_healthy" not in signals.names()
    with pytest.raises(ValueError, match=r"^simulated plant period_s = 0 must be > 0$"):
        SimulatedPlantIO(cfg, signals, clock=clock, period_s=0)
