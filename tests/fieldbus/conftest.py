"""Async tests here run on asyncio through anyio's pytest plugin (mark modules `pytest.mark.anyio`)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import structlog


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture(autouse=True)
def _fresh_structlog() -> Iterator[None]:
    """CLI commands configure structlog onto the runner's stream; don't let that outlive the test."""
    yield
    structlog.reset_defaults()
