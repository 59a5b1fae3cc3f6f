"""A scripted controller for the control channel tests: records calls, refuses on cue."""

from __future__ import annotations

import asyncio
from typing import Any

from edge.errors import EdgeError


class Refused(EdgeError):
    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint


class FakeController:
    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.mode = "Production"
        self.angle_deg = 0.0
        self.explode = False
        self.capture_s = 0.0  # how long a capture takes
        self.job: dict[str, str] = {}  # the job `status` reports while a capture runs

    def _need_maintenance(self, what: str) -> None:
        if self.mode != "Maintenance":
            raise Refused(
                f"{what} needs unit mode Maintenance (now {self.mode})",
                f"run `edge unit-mode maintenance`, then `edge {what}`",
            )

    async def status(self) -> dict[str, Any]:
        self.calls.append(("status", None))
        if self.explode:
            raise ZeroDivisionError("division by zero")
        return {
            "state": "Idle",
            "unit_mode": self.mode,
            "rail": {"angle_deg": self.angle_deg},
            "counters": {"ok": 3},
            **({"maintenance": dict(self.job)} if self.job else {}),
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
        for step in ("view 1/2: grabbing at -60 deg", "view 2/2: grabbing at 60 deg"):
            self.job = {"job": "capture", "step": step}
            await asyncio.sleep(self.capture_s / 2)
        self.job = {}
        if out_dir.endswith("full"):
            raise Refused("capture failed: disk full")
        return out_dir

    async def command(self, command: str) -> dict[str, Any]:
        self.calls.append(("command", command))
        if command != "clear":
            raise Refused(f"command {command.title()} is not legal in state Aborted", "run `edge clear`")
        return {"command": "Clear", "from": "Aborted", "state": "Stopped"}

    async def set_unit_mode(self, mode: str) -> None:
        self.calls.append(("set_unit_mode", mode))
        if mode not in ("Production", "Maintenance", "Manual"):
            raise Refused(f"unknown unit mode {mode!r}")
        self.mode = mode
