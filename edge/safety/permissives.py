"""Where each permissive's reading comes from: a GPIO input, a fieldbus signal, or the rig itself.

Every source answers `read(now_s)` with a `Reading`; a source that cannot be read answers "does
not hold" with the reason, never raises, so a broken input can only stop motion.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from edge.errors import ConfigError
from edge.safety.interlock import Reading
from edge.safety.signals import SignalReader
from edge.typing import PinFactory, PinName


class PermissiveSource(Protocol):
    """One permissive's input."""

    def read(self, now_s: float) -> Reading: ...

    def close(self) -> None: ...


class GpioPermissive:
    """A digital input (gpiozero ``DigitalInputDevice`` on an injected pin factory).

    ``holds_when_active``: the permissive holds while the input is active, e.g. the safety relay's
    auxiliary contact for the e-stop chain, or a guard switch that is closed when the guard is.
    """

    def __init__(
        self,
        label: str,
        pin: PinName,
        *,
        pin_factory: PinFactory | None,
        pull_up: bool | None = True,
        active_state: bool | None = None,
        holds_when_active: bool = True,
    ) -> None:
        from gpiozero import DigitalInputDevice
        from gpiozero.exc import GPIOZeroError

        self.label = label
        self._holds_when_active = holds_when_active
        try:
            self._device = DigitalInputDevice(
                pin, pull_up=pull_up, active_state=active_state, pin_factory=pin_factory
            )
        except GPIOZeroError as exc:
            raise ConfigError(f"{label}: cannot open input pin {pin!r} ({exc})") from exc
        self._pin = pin

    def read(self, now_s: float) -> Reading:
        try:
            active = bool(self._device.is_active)
        except Exception as exc:  # any failure to read is "does not hold"
            return Reading(False, f"input {self._pin} unreadable ({exc})")
        holds = active == self._holds_when_active
        return Reading(holds, f"input {self._pin} is {'active' if active else 'inactive'}")

    def close(self) -> None:
        self._device.close()


class SignalPermissive:
    """A named signal written by the fieldbus (e.g. ``plc.conveyor_running``), fresh within max_age_s."""

    def __init__(
        self, label: str, table: SignalReader, name: str, *, holds_when: bool, max_age_s: float
    ) -> None:
        self.label = label
        self._table = table
        self._name = name
        self._holds_when = holds_when
        self._max_age_s = max_age_s

    def read(self, now_s: float) -> Reading:
        sig = self._table.get(self._name)
        if sig is None:
            return Reading(False, f"signal {self._name} has never been received")
        age = now_s - sig.updated_s
        if age > self._max_age_s:
            return Reading(False, f"signal {self._name} is {age:.2f} s old (limit {self._max_age_s:g} s)")
        value = bool(sig.value)
        return Reading(value == self._holds_when, f"signal {self._name} = {sig.value!r}")

    def close(self) -> None:
        return None


class HeartbeatPermissive:
    """Holds while a counter signal (the PLC's heartbeat) keeps changing within ``timeout_s``."""

    def __init__(self, label: str, table: SignalReader, name: str, *, timeout_s: float) -> None:
        self.label = label
        self._table = table
        self._name = name
        self._timeout_s = timeout_s

    def read(self, now_s: float) -> Reading:
        sig = self._table.get(self._name)
        if sig is None:
            return Reading(False, f"heartbeat {self._name} has never been received")
        age = now_s - sig.changed_s
        if age > self._timeout_s:
            return Reading(
                False, f"heartbeat {self._name} unchanged for {age:.2f} s (limit {self._timeout_s:g} s)"
            )
        return Reading(True, f"heartbeat {self._name} = {sig.value!r}, changed {age:.2f} s ago")

    def close(self) -> None:
        return None


class RigHomedPermissive:
    """Holds while every axis of the rig is homed."""

    def __init__(self, is_homed: Callable[[], bool]) -> None:
        self._is_homed = is_homed

    def read(self, now_s: float) -> Reading:
        homed = self._is_homed()
        return Reading(homed, "rig homed" if homed else "rig not homed")

    def close(self) -> None:
        return None
