"""A scripted controller for the control channel tests: records calls, refuses on cue."""

from __future__ import annotations

from typing import Any

from edge.errors import EdgeError


class Refused(EdgeError):
    pass


class FakeController:
    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.mode = "Production"
        self.angle_deg = 0.0
        self.explode = False

    def _need_maintenance(self, what: str) -> None:
        if self.mode != "Maintenance":
            raise Refused(f"{what} needs unit mode Maintenance (now {self.mode})")

    async def status(self) -> dict[str, Any]:
        self.calls.append(("status", None))
        if self.explode:
            raise ZeroDivisionError("division by zero")
        return {
            "state": "Idle",
            "unit_mode": self.mode,
            "rail": {"angle_deg": self.angle_deg},
            "counters": {"ok": 3},
        }

    async def home(self) -> None:
        self.calls.append(("home", None))
        self._need_maintenance("home")
        self.angle_deg = 0.0

    async def jog(self, angle_deg: float) -> None:
        self.calls.append(("jog", angle_deg))
        self._need_maintenance("jog")
        self.angle_deg = angle_deg

    async def capture(self, out_dir: str) -> str:
        self.calls.append(("capture", out_dir))
        self._need_maintenance("capture")
        return out_dir

    async def reset(self) -> None:
        self.calls.append(("reset", None))

    async def set_unit_mode(self, mode: str) -> None:
        self.calls.append(("set_unit_mode", mode))
        if mode not in ("Production", "Maintenance", "Manual"):
            raise Refused(f"unknown unit mode {mode!r}")
        self.mode = mode
