"""What `edge status` says about the station beyond its state: the PLC link, the software version,
the uptime, the calibration in use (and whether a newer one waits for a restart), and the fieldbus
endpoints that run in processes of their own.

`StationAbout` is read on every status request; it only looks at the signal table, two clocks and
the calibration directory's file names (the files themselves are read once, at start).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from edge import __version__
from edge.calibration.store import KINDS, calibration_files, latest_calibration
from edge.errors import CalibrationError
from edge.safety.signals import SignalReader


def _calibration_in_use(state_dir: Path) -> dict[str, dict[str, Any]]:
    """The newest calibration of each kind at start, as the assembly folded it into the config."""
    out: dict[str, dict[str, Any]] = {}
    for kind in KINDS:
        try:
            doc = latest_calibration(state_dir, kind)
        except CalibrationError:
            continue  # the assembly refused it already, or will at the next start
        if doc is not None:
            out[kind] = {"file": Path(doc["path"]).name, "created": str(doc.get("created", ""))}
    return out


def _age_s(iso: str, now: datetime) -> float | None:
    try:
        return max(0.0, (now - datetime.fromisoformat(iso)).total_seconds())
    except ValueError:
        return None


class StationAbout:
    """The status fields that describe the station itself (see the module docstring)."""

    def __init__(
        self,
        *,
        signals: SignalReader,
        heartbeat_signal: str | None,
        now_s: Callable[[], float],
        state_dir: str | Path,
        wall: Callable[[], datetime] = lambda: datetime.now(UTC),
        monotonic: Callable[[], float] = time.monotonic,
        endpoints: Callable[[], Iterable[Any]] = tuple,
    ) -> None:
        self._signals, self._hb, self._now_s = signals, heartbeat_signal, now_s
        self._state_dir = Path(state_dir)
        self._wall, self._monotonic = wall, monotonic
        self._endpoints = endpoints  # the fieldbus endpoints: those in a process of their own say so
        self._started = monotonic()
        self._started_at = wall()
        self._in_use = _calibration_in_use(self._state_dir)

    def __repr__(self) -> str:
        return f"<StationAbout {self._state_dir} since {self._started_at.isoformat()}>"

    def plc_link(self) -> dict[str, Any]:
        """When the PLC last wrote its heartbeat, on the station clock (None: never)."""
        sig = None if self._hb is None else self._signals.get(self._hb)
        return {
            "heartbeat_signal": self._hb,
            "last_write_age_s": None if sig is None else max(0.0, self._now_s() - sig.updated_s),
            "last_change_age_s": None if sig is None else max(0.0, self._now_s() - sig.changed_s),
        }

    def calibration(self) -> dict[str, Any]:
        """The calibration in use, each file's age, and the kinds with a newer file on disk (which
        apply only after a restart)."""
        now = self._wall()
        in_use = {kind: {**doc, "age_s": _age_s(doc["created"], now)} for kind, doc in self._in_use.items()}
        newer = []
        for kind in KINDS:
            files = calibration_files(self._state_dir, kind)
            used = self._in_use.get(kind, {}).get("file")
            if files and files[-1].name != used:
                newer.append(kind)
        return {"in_use": in_use, "newer_on_disk": newer, "restart_needed": bool(newer)}

    def __call__(self) -> dict[str, Any]:
        return {
            "version": __version__,
            "started_at": self._started_at.isoformat(timespec="seconds"),
            "uptime_s": self._monotonic() - self._started,
            "plc": self.plc_link(),
            "calibration": self.calibration(),
            "processes": self.processes(),
        }

    def processes(self) -> dict[str, dict[str, Any]]:
        """Each fieldbus endpoint that runs in a process of its own (the OPC UA server, by default):
        its process id (None while it is being replaced) and how often it was restarted."""
        return {ep.name: ep.process_status() for ep in self._endpoints() if hasattr(ep, "process_status")}


__all__ = ["StationAbout"]
