"""The station's side of the local control channel: `edge status|home|jog|capture|reset|unit-mode`.

`StationControl` adapts a `MaintenanceApi` (the station's, `edge.controller.maintenance`) to
`edge.maintenance.control.ControlHandler`; every refusal (wrong unit mode, an interlock open, the
rig busy) comes back as the station's own `StationError` message, which the control server sends
to the CLI as one line.  It knows only this Protocol, never the station.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol


class MaintenanceApi(Protocol):
    """What the control channel needs of the station."""

    def status(self) -> dict[str, Any]: ...

    async def home(self) -> float: ...

    async def jog(self, angle_deg: float) -> float: ...

    async def capture(self, out_dir: str | Path) -> Path: ...

    async def command(self, name: str) -> dict[str, Any]: ...

    def set_unit_mode(self, mode: str) -> None: ...


class StationControl:
    """`ControlHandler` over the station's maintenance API."""

    def __init__(self, api: MaintenanceApi) -> None:
        self.api = api

    def __repr__(self) -> str:
        return f"<StationControl {self.api!r}>"

    async def status(self) -> dict[str, Any]:
        return self.api.status()

    async def home(self) -> None:
        await self.api.home()

    async def jog(self, angle_deg: float) -> None:
        await self.api.jog(angle_deg)

    async def capture(self, out_dir: str) -> str:
        return str(await self.api.capture(out_dir))

    async def command(self, command: str) -> dict[str, Any]:
        return await self.api.command(command)

    async def set_unit_mode(self, mode: str) -> None:
        self.api.set_unit_mode(mode)


__all__ = ["MaintenanceApi", "StationControl"]
