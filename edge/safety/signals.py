"""The seam between the fieldbus and the interlocks: named signals with the time they were last updated.

The fieldbus layer (Modbus registers, OPC UA nodes) writes what it reads from the PLC into a
`SignalTable`; the permissives read it through the `SignalReader` Protocol and treat a signal that
is missing or older than its allowed age as "not holding".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from edge.errors import EdgeError

SignalValue = bool | int | float


class SignalError(EdgeError, ValueError):
    """A signal name or value is unusable."""


@dataclass(frozen=True)
class Signal:
    value: SignalValue
    updated_s: float  # when it was last written, on the station clock
    changed_s: float  # when its value last changed (a heartbeat counter must keep this recent)


class SignalReader(Protocol):
    """What the interlocks read: the last value of a named signal, or None if never written."""

    def get(self, name: str) -> Signal | None: ...


class SignalWriter(Protocol):
    """What the fieldbus writes."""

    def set(self, name: str, value: SignalValue, now_s: float) -> None: ...


class SignalTable:
    """A plain in-process table of signals; implements both `SignalReader` and `SignalWriter`."""

    def __init__(self) -> None:
        self._signals: dict[str, Signal] = {}

    def set(self, name: str, value: SignalValue, now_s: float) -> None:
        if not isinstance(name, str) or not name:
            raise SignalError(f"signal name {name!r} must be a non-empty string")
        if isinstance(value, bool):
            pass
        elif isinstance(value, int | float):
            if isinstance(value, float) and not math.isfinite(value):
                raise SignalError(f"signal {name}: value {value!r} is not a finite number")
        else:
            raise SignalError(f"signal {name}: value {value!r} is not a bool or a number")
        prev = self._signals.get(name)
        changed_s = prev.changed_s if prev is not None and prev.value == value else now_s
        self._signals[name] = Signal(value, now_s, changed_s)

    def get(self, name: str) -> Signal | None:
        return self._signals.get(name)

    def names(self) -> list[str]:
        return sorted(self._signals)

    def __repr__(self) -> str:
        return f"SignalTable({len(self._signals)} signals)"
