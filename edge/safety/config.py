"""The `[safety]` config section: where each permissive is read from.

Each of ``estop_healthy``, ``guard_closed``, ``conveyor_stopped`` and ``plc_heartbeat_fresh`` has a
source: ``gpio`` (an input pin on this controller), ``signal`` (a named signal the fieldbus writes
from a Modbus register or an OPC UA node) or, for the heartbeat, ``heartbeat`` (a counter signal
that must keep changing).  ``rig_homed`` comes from the axes and ``no_latched_fault`` from the
interlock itself, so neither is configurable.  There is deliberately no way to switch a permissive
off: a source that is missing or unreadable reads as "does not hold".

The defaults read every input from signals, which the simulated station writes; a real station
configures the e-stop and guard inputs as ``gpio``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from edge.config_base import Section, unit
from edge.typing import PinName


class GpioSource(Section):
    source: Literal["gpio"]
    pin: PinName
    pull_up: bool = Field(default=True, description="Pull-up (switch to ground) or pull-down")
    holds_when_active: bool = Field(
        default=True, description="The permissive holds while the input is active"
    )


class SignalSource(Section):
    source: Literal["signal"]
    signal: str = Field(min_length=1, description="Name in the signal table, e.g. plc.conveyor_running")
    holds_when: bool = Field(default=True, description="The signal value for which the permissive holds")
    max_age_s: float = Field(default=0.5, gt=0, le=10, json_schema_extra=unit("s"))


class HeartbeatSource(Section):
    source: Literal["heartbeat"]
    signal: str = Field(min_length=1)
    timeout_s: float = Field(default=1.0, gt=0, le=30, json_schema_extra=unit("s"))


InputSource = Annotated[GpioSource | SignalSource, Field(discriminator="source")]
HeartbeatInput = Annotated[GpioSource | SignalSource | HeartbeatSource, Field(discriminator="source")]


class SafetySection(Section):
    """The `[safety]` section."""

    poll_s: float = Field(
        default=0.02, ge=0.001, le=0.5, json_schema_extra=unit("s"), description="Watch period"
    )
    estop_healthy: InputSource = Field(
        default_factory=lambda: SignalSource(source="signal", signal="io.estop_healthy", holds_when=True)
    )
    guard_closed: InputSource = Field(
        default_factory=lambda: SignalSource(source="signal", signal="io.guard_closed", holds_when=True)
    )
    conveyor_stopped: InputSource = Field(
        default_factory=lambda: SignalSource(source="signal", signal="plc.conveyor_running", holds_when=False)
    )
    plc_heartbeat_fresh: HeartbeatInput = Field(
        default_factory=lambda: HeartbeatSource(source="heartbeat", signal="plc.heartbeat", timeout_s=1.0)
    )

    def claimed_pins(self) -> list[tuple[str, PinName]]:
        """The Pi pins the ``gpio`` sources read, as (config key, pin)."""
        pins: list[tuple[str, PinName]] = []
        for perm in ("estop_healthy", "guard_closed", "conveyor_stopped", "plc_heartbeat_fresh"):
            src = getattr(self, perm)
            if isinstance(src, GpioSource):
                pins.append((f"safety.{perm}", src.pin))
        return pins
