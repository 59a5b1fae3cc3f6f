"""One contract every `FieldbusEndpoint` keeps, run against each back-end (as gpiozero runs its pin
contract against every factory)."""

from __future__ import annotations

import socket
from collections.abc import Callable
from pathlib import Path

import pytest
from gpiozero.pins.mock import MockFactory

from edge.fieldbus.base import FieldbusEndpoint, StationStatus
from edge.fieldbus.config import ModbusSection, OpcUaSection
from edge.fieldbus.gpio import GpioInputs
from edge.fieldbus.modbus_client import ModbusClient
from edge.fieldbus.modbus_server import ModbusServer
from edge.fieldbus.opcua_server import OpcUaServer
from edge.fieldbus.process import ProcessEndpoint
from edge.fieldbus.sim import MemoryEndpoint
from edge.fieldbus.threaded import ThreadedEndpoint
from edge.gpio.config import GpioSection
from edge.packml import State
from tests.fieldbus.helpers import result
from tests.fieldbus.test_modbus_client import ScriptedPlc, VirtualSleep
from tests.fieldbus.test_modbus_server import Never

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(60)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


BUILDERS: dict[str, Callable[[Path], FieldbusEndpoint]] = {
    "memory": lambda tmp: MemoryEndpoint(),
    "modbus-server": lambda tmp: ModbusServer(ModbusSection(port=0), sleep=Never()),
    "modbus-client": lambda tmp: ModbusClient(
        ModbusSection.model_validate({"mode": "client"}), connect=ScriptedPlc(0), sleep=VirtualSleep()
    ),
    "opcua": lambda tmp: OpcUaServer(OpcUaSection(port=_free_port()), "contract", tmp),
    "opcua-own-thread": lambda tmp: ThreadedEndpoint(
        OpcUaServer(OpcUaSection(port=_free_port()), "contract", tmp)
    ),
    "opcua-own-process": lambda tmp: ProcessEndpoint(
        "edge.fieldbus.opcua_server:OpcUaServer",
        {"cfg": OpcUaSection(port=_free_port()), "station_name": "contract", "state_dir": tmp},
        name="opcua",
    ),
    "gpio": lambda tmp: GpioInputs(GpioSection(pin_factory="mock"), pin_factory=MockFactory()),
}


@pytest.mark.parametrize("kind", list(BUILDERS))
async def test_endpoint_contract(kind: str, tmp_path: Path) -> None:
    ep = BUILDERS[kind](tmp_path)
    assert isinstance(ep.name, str) and ep.name
    await ep.start(lambda e: None)
    try:
        assert repr(ep)
        await ep.show_status(StationStatus(state=State.IDLE, ready=True))
        await ep.show_result(result(1))
        await ep.show_result(result(2))  # queued behind 1 where there is a handshake, never an error
    finally:
        await ep.aclose()
    await ep.aclose()  # closing twice is harmless
