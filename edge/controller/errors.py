"""The station controller's own error."""

from __future__ import annotations

from edge.errors import EdgeError


class StationError(EdgeError, RuntimeError):
    """A maintenance request the station refuses (wrong mode, interlocks open, busy)."""


__all__ = ["StationError"]
