"""The `[control]` config section: where the controller's local control socket lives and who may use it."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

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
        description="Group allowed to use the socket (mode 0660); unset: the controller's own group",
    )
    max_request_bytes: int = Field(65536, ge=256, le=1_048_576, description="Longest request line accepted")


SYSTEM_CONFIG = Path("/etc/edge/edge.toml")


def resolve_config_path(given: Path | None, env: Mapping[str, str] | None = None) -> Path | None:
    """The config a technician's command uses: ``--config``, else ``$EDGE_CONFIG``, else the installed one.

    On an installed station `edge status` then needs no options; on a laptop (no /etc/edge) the
    defaults apply.
    """
    if given is not None:
        return given
    environ = os.environ if env is None else env
    if environ.get("EDGE_CONFIG"):
        return Path(environ["EDGE_CONFIG"])
    return SYSTEM_CONFIG if SYSTEM_CONFIG.is_file() else None
