"""The station controller's own error."""

from __future__ import annotations

from edge.errors import EdgeError


class StationError(EdgeError, RuntimeError):
    """A maintenance request the station refuses (wrong mode, interlocks open, busy), with a
    ``hint``: what the technician can do next (`edge.controller.recovery`)."""

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint


__all__ = ["StationError"]
