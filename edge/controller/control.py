"""The station's side of the local control channel: `edge status|home|jog|capture|reset|unit-mode`.

`StationControl` adapts the station's maintenance API to `edge.maintenance.control.ControlHandler`;
every refusal (wrong unit mode, an interlock open, the rig busy) comes back as the station's own
`StationError` message, which the control server sends to the CLI as one line.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from edge.controller.station import Station


class StationControl:
    """`ControlHandler` over a running `Station`."""

    def __init__(self, station: Station) -> None:
        self.station = station

    async def status(self) -> dict[str, Any]:
        return self.station.status()

    async def home(self) -> None:
        await self.station.home()

    async def jog(self, angle_deg: float) -> None:
        await self.station.jog(angle_deg)

    async def capture(self, out_dir: str) -> str:
        return str(await self.station.capture(out_dir))

    async def reset(self) -> None:
        await self.station.reset()

    async def set_unit_mode(self, mode: str) -> None:
        self.station.set_unit_mode(mode)
