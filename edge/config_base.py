"""Building blocks for config sections, kept apart so subsystem sections import no root config."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict


def unit(u: str) -> dict[str, Any]:
    """Field metadata carrying a physical unit, shown in error messages and in the example config."""
    return {"unit": u}


class Section(BaseModel):
    """Base of every config section: unknown keys are errors, not silently ignored."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)
