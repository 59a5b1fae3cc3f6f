"""Vision commands: `edge sim-scene`, `edge measure`, `edge bench accuracy|pipeline`."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add the vision commands to the top-level app."""
