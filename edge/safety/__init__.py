"""Interlocks: software permissives that refuse and stop motion.  Not a safety function.

See docs/safety.md.  `interlock` holds the pure rules, `permissives` the input sources, `signals`
the seam the fieldbus writes into (`SignalTable`: name -> value, when written, when changed),
`supervisor` the async shell the station controller runs, `sim` the simulated plant that writes
those signals on a station without hardware, and `build_supervisor` assembles it from ``[safety]``.
"""

from __future__ import annotations

from edge.clock import Clock
from edge.safety.config import GpioSource, HeartbeatSource, SafetySection, SignalSource
from edge.safety.interlock import Permissive
from edge.safety.permissives import GpioPermissive, HeartbeatPermissive, PermissiveSource, SignalPermissive
from edge.safety.signals import SignalReader
from edge.safety.supervisor import SafetySupervisor
from edge.typing import PinFactory


def build_supervisor(
    cfg: SafetySection, *, clock: Clock, signals: SignalReader, pin_factory: PinFactory | None = None
) -> SafetySupervisor:
    """A supervisor reading each permissive from its configured source (attach the rig afterwards)."""
    sources: dict[Permissive, PermissiveSource] = {}
    try:
        for perm in (
            Permissive.ESTOP_HEALTHY,
            Permissive.GUARD_CLOSED,
            Permissive.CONVEYOR_STOPPED,
            Permissive.PLC_HEARTBEAT_FRESH,
        ):
            src = getattr(cfg, perm.value)
            label = f"safety.{perm.value}"
            if isinstance(src, GpioSource):
                sources[perm] = GpioPermissive(
                    label,
                    src.pin,
                    pin_factory=pin_factory,
                    pull_up=src.pull_up,
                    holds_when_active=src.holds_when_active,
                )
            elif isinstance(src, SignalSource):
                sources[perm] = SignalPermissive(
                    label, signals, src.signal, holds_when=src.holds_when, max_age_s=src.max_age_s
                )
            elif isinstance(src, HeartbeatSource):
                sources[perm] = HeartbeatPermissive(label, signals, src.signal, timeout_s=src.timeout_s)
    except BaseException:
        for opened in sources.values():
            opened.close()
        raise
    return SafetySupervisor(sources, clock=clock, poll_s=cfg.poll_s)
