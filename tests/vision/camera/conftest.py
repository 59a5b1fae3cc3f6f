"""Camera driver tests: async on asyncio through anyio's pytest plugin; structlog fresh per test."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import structlog


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture(autouse=True)
def _fresh_logging() -> Iterator[None]:
    # A CLI command under CliRunner configures structlog onto a stream that is closed afterwards.
    structlog.reset_defaults()
    yield
    structlog.reset_defaults()
