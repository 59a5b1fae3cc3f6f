"""``--faults NAME@BAG[,NAME@BAG...]``: which simulated fault hits which bag, parsed strictly.

What each fault does on the simulated station, and the state it ends in (docs/station.md):

* ``estop``: the e-stop is pressed while the rig moves to its first angle.  The rig stops and is
  de-energised, fault 101 latches, the bag ends ``failed``/``interlock``, PackML goes to Aborted.
  The simulated operator releases the e-stop after ``[sim] operator_delay_s`` and sends Clear, Reset
  (which homes the rig) and Start, as a real one would.
* ``stall``: the rail jams on its first move: fault 201 latches, the bag ends
  ``failed``/``motion_fault``, Aborted; the operator clears it the same way.
* ``camera-timeout``: the camera delivers nothing for ``[sim] camera_outage_s``; the view's grab
  and its retries time out, the rig parks, the bag ends ``failed``/``camera_timeout`` and the station
  stays in Execute for the next bag.
* ``bad-frame``: the camera delivers one corrupt frame; it is caught before the measurement, the
  view is grabbed again and the bag is measured normally (a warning is logged).
* ``plc-disconnect``: the PLC drops its connection just as the bag's result is published, for
  ``[sim] plc_outage_s``.  The result waits in the journal (and in the register image), the station
  waits for its acknowledge and takes no new bag; when the PLC reconnects it reads the result and
  acknowledges it.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from enum import Enum

from edge.errors import EdgeError


class FaultName(Enum):
    PLC_DISCONNECT = "plc-disconnect"
    ESTOP = "estop"
    CAMERA_TIMEOUT = "camera-timeout"
    STALL = "stall"
    BAD_FRAME = "bad-frame"


KNOWN = ", ".join(f.value for f in FaultName)


class FaultSpecError(EdgeError, ValueError):
    """A ``--faults`` item that does not parse."""


@dataclass(frozen=True)
class FaultPlan:
    """Faults by bag number (1 = the first bag of this run)."""

    by_bag: dict[int, frozenset[FaultName]]

    def at(self, bag: int) -> frozenset[FaultName]:
        return self.by_bag.get(bag, frozenset())

    def __bool__(self) -> bool:
        return bool(self.by_bag)

    def needs_plc(self) -> bool:
        """Whether a planned fault is played by the built-in simulated PLC (a PLC disconnect)."""
        return any(FaultName.PLC_DISCONNECT in f for f in self.by_bag.values())

    def describe(self) -> str:
        return ",".join(
            f"{f.value}@{b}" for b in sorted(self.by_bag) for f in sorted(self.by_bag[b], key=str)
        )


NO_FAULTS = FaultPlan({})


def parse_faults(spec: str | None, bags: int | None = None) -> FaultPlan:
    """Parse ``NAME@BAG,...``; an error names the bad item and what is wrong with it."""
    if spec is None or not spec.strip():
        return NO_FAULTS
    by_bag: dict[int, set[FaultName]] = {}
    for raw in spec.split(","):
        item = raw.strip()
        if not item:
            raise FaultSpecError(f"--faults {spec!r}: empty item (write NAME@BAG, separated by commas)")
        name, sep, bag_text = item.partition("@")
        if not sep:
            raise FaultSpecError(f"--faults item {item!r}: expected NAME@BAG, e.g. estop@3")
        try:
            fault = FaultName(name.strip())
        except ValueError:
            raise FaultSpecError(
                f"--faults item {item!r}: unknown fault {name.strip()!r} (known: {KNOWN})"
            ) from None
        try:
            bag = int(bag_text.strip())
        except ValueError:
            raise FaultSpecError(
                f"--faults item {item!r}: bag {bag_text.strip()!r} is not a whole number"
            ) from None
        if bag < 1:
            raise FaultSpecError(f"--faults item {item!r}: bag numbers start at 1")
        if bags is not None and bag > bags:
            raise FaultSpecError(f"--faults item {item!r}: bag {bag} is beyond --bags {bags}")
        by_bag.setdefault(bag, set()).add(fault)
    return FaultPlan({b: frozenset(f) for b, f in by_bag.items()})


def random_faults(bags: int, rate: float, seed: int) -> FaultPlan:
    """A reproducible random plan: each bag gets one random fault with probability ``rate``."""
    if not 0.0 <= rate <= 1.0:
        raise FaultSpecError(f"fault rate {rate!r} must be between 0 and 1")
    rng = random.Random(seed)
    names = list(FaultName)
    by_bag = {b: frozenset({rng.choice(names)}) for b in range(1, bags + 1) if rng.random() < rate}
    return FaultPlan(by_bag)
