"""The simulated plant's side of the permissives: what the PLC and the field inputs would report.

`SimulatedPlantIO` writes into the `SignalTable` exactly what the fieldbus layer would write on a
real station (the signal names come from ``[safety]``), refreshed every ``period_s``: the e-stop
chain, the guard, the conveyor and a PLC heartbeat counter.  Tests and demos change its attributes
(press the e-stop, open the guard, start the conveyor, kill the PLC) and the interlocks react as
they would on the real plant.  Permissives configured as GPIO inputs are not touched.
"""

from __future__ import annotations

from edge.clock import Clock
from edge.safety.config import HeartbeatSource, SafetySection, SignalSource
from edge.safety.signals import SignalTable


class SimulatedPlantIO:
    """A healthy, idle plant until told otherwise."""

    def __init__(
        self, cfg: SafetySection, signals: SignalTable, *, clock: Clock, period_s: float = 0.1
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"simulated plant period_s = {period_s!r} must be > 0")
        self._cfg = cfg
        self._signals = signals
        self._clock = clock
        self._period_s = period_s
        self.estop_healthy = True
        self.guard_closed = True
        self.conveyor_running = False
        self.plc_alive = True  # False: the PLC's heartbeat counter freezes
        self.fieldbus_alive = True  # False: no signal is refreshed any more
        self._beat = 0

    def publish(self) -> None:
        """Write every simulated signal once, as one fieldbus poll would."""
        if not self.fieldbus_alive:
            return
        if self.plc_alive:
            self._beat = (self._beat + 1) & 0xFFFF
        now = self._clock.now()
        values = {
            "estop_healthy": self.estop_healthy,
            "guard_closed": self.guard_closed,
            "conveyor_stopped": not self.conveyor_running,
        }
        for name, holds in values.items():
            src = getattr(self._cfg, name)
            if isinstance(src, SignalSource):
                # the signal carries the plant's state; holds_when says which value means "holds"
                self._signals.set(src.signal, holds if src.holds_when else not holds, now)
        hb = self._cfg.plc_heartbeat_fresh
        if isinstance(hb, HeartbeatSource):
            self._signals.set(hb.signal, self._beat, now)
        elif isinstance(hb, SignalSource):
            self._signals.set(hb.signal, self.plc_alive if hb.holds_when else not self.plc_alive, now)

    async def run(self) -> None:
        """Publish every ``period_s`` until cancelled."""
        while True:
            self.publish()
            await self._clock.sleep(self._period_s)
