"""Fleet tests: async on asyncio through anyio's pytest plugin, against real Mosquitto brokers.

Fixtures:

* ``broker``: a started `Mosquitto` on a free loopback port (plain ``mqtt://``, anonymous, persistence
  on) in the test's tmp_path; stopped at teardown.
* ``tls_broker``: the same over ``mqtts://`` with the session's ``test_ca``, anonymous refused, one user:
  ``tls_broker.passwords == {STATION_USER: STATION_PASSWORD}``; ``tls_broker.tls.ca_cert`` is the CA.
  Log in with ``tls_broker.broker_settings(STATION_USER, tls_broker.passwords[STATION_USER])``.
* ``test_ca``: a `TlsFiles` (CA + server certificate for localhost and 127.0.0.1), made once a session.

Without mosquitto installed the broker fixtures skip, unless ``EDGE_REQUIRE_MOSQUITTO=1`` (CI): then
they fail.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog

from edge.fleet.mosquitto import BrokerNotInstalled, Mosquitto, TlsFiles, find_mosquitto, make_test_ca

STATION_USER = "station"
STATION_PASSWORD = "grain-bag-7Qx"


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture(autouse=True)
def _fresh_structlog() -> Iterator[None]:
    yield
    structlog.reset_defaults()


def require_mosquitto() -> Path:
    """The broker binary; skips the test when it is missing (fails under ``EDGE_REQUIRE_MOSQUITTO=1``)."""
    try:
        return find_mosquitto()
    except BrokerNotInstalled as exc:
        if os.environ.get("EDGE_REQUIRE_MOSQUITTO") == "1":
            pytest.fail(f"EDGE_REQUIRE_MOSQUITTO=1, but {exc}")
        pytest.skip("mosquitto is not installed: sudo apt-get install mosquitto")


@pytest.fixture(scope="session")
def test_ca(tmp_path_factory: pytest.TempPathFactory) -> TlsFiles:
    return make_test_ca(tmp_path_factory.mktemp("test-ca"))


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Mosquitto]:
    require_mosquitto()
    with Mosquitto(tmp_path / "broker") as b:
        yield b


@pytest.fixture
def tls_broker(tmp_path: Path, test_ca: TlsFiles) -> Iterator[Mosquitto]:
    require_mosquitto()
    with Mosquitto(tmp_path / "tls-broker", tls=test_ca, passwords={STATION_USER: STATION_PASSWORD}) as b:
        yield b
