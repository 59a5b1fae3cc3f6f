"""Which bag arrivals the station takes: one bag at a time, pure (no I/O, no asyncio).

A station holds one bag.  An arrival (the PLC's trigger, the photo-eye, SCADA's Trigger method)
while a bag is held (its cycle runs, or its result waits for the ack), or within ``debounce_s`` of
the last accepted arrival, is refused and counted: issue 18 saw 20 triggers in 8 ms become 20
back-to-back cycles on one bag.  A refused arrival of the photo-eye (source ``gpio``) is chatter
(its beam flickering on the bag it already reported) and counted as such too.  The counts and the
last refusal are on the buses (`StationStatus.arrivals`) and in ``edge status``.
"""

from __future__ import annotations

from dataclasses import dataclass

from edge.fieldbus.base import ArrivalRefusal

#: The source name of the photo-eye's arrivals (`edge.fieldbus.gpio`).
PHOTO_EYE_SOURCE = "gpio"


@dataclass(frozen=True)
class Verdict:
    refusal: ArrivalRefusal

    @property
    def accepted(self) -> bool:
        return self.refusal is ArrivalRefusal.NONE


class ArrivalGate:
    """Decides each arrival; `release` when the held bag's cycle has ended."""

    def __init__(self, debounce_s: float) -> None:
        if not debounce_s >= 0:
            raise ValueError(f"arrival debounce_s must be >= 0, got {debounce_s!r}")
        self.debounce_s = debounce_s
        self.holding = False
        self.accepted = 0
        self.refused = 0
        self.chatter = 0  # photo-eye arrivals refused inside the debounce
        self.last_refusal = ArrivalRefusal.NONE
        self._last_accept_s: float | None = None

    def __repr__(self) -> str:
        held = "holding" if self.holding else "free"
        return f"<ArrivalGate {held} accepted={self.accepted} refused={self.refused}>"

    def offer(self, source: str, now_s: float) -> Verdict:
        """An arrival from ``source`` at ``now_s``: taken (the gate now holds a bag) or refused."""
        if self.holding:
            return self._refuse(ArrivalRefusal.BAG_HELD, source)
        if self._last_accept_s is not None and now_s - self._last_accept_s < self.debounce_s:
            return self._refuse(ArrivalRefusal.DEBOUNCE, source)
        self.holding = True
        self.accepted += 1
        self._last_accept_s = now_s
        return Verdict(ArrivalRefusal.NONE)

    def release(self) -> None:
        """The held bag's cycle ended (its result acked, or the bag failed): the next may come."""
        self.holding = False

    def _refuse(self, why: ArrivalRefusal, source: str) -> Verdict:
        self.refused += 1
        self.last_refusal = why
        if source == PHOTO_EYE_SOURCE:  # the eye re-made while its bag is in: the beam chatters
            self.chatter += 1
        return Verdict(why)
