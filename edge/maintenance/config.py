"""The `[control]` config section: where the controller's local control socket lives and who may use it."""

from __future__ import annotations

from pydantic import Field

from edge.config_base import Section


class ControlSection(Section):
    socket_path: str | None = Field(
        None,
        min_length=1,
        description="Unix socket of the control channel (default: <station.state_dir>/control.sock)",
    )
    group: str | None = Field(
        None,
        min_length=1,
        max_length=32,
        description="Group allowed to use the socket (mode 0660); None: our own",
    )
    max_request_bytes: int = Field(65536, ge=256, le=1_048_576, description="Longest request line accepted")
