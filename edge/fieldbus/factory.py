"""Build the configured fieldbus endpoints by name, importing each driver only when it is used
(a laptop running --sim needs neither lgpio nor a PLC)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from edge.fieldbus.base import FieldbusEndpoint, FieldbusHub
from edge.fieldbus.config import FieldbusSettings


def sim_config(settings: FieldbusSettings) -> FieldbusSettings:
    """The simulated station's overrides: loopback only, mock pins, None policy and auto-trust on."""
    modbus = settings.modbus.model_copy(update={"bind_host": "127.0.0.1"})
    opcua = settings.opcua.model_copy(
        update={"bind_host": "127.0.0.1", "allow_none_policy": True, "auto_trust_clients": True}
    )
    gpio = settings.gpio.model_copy(update={"pin_factory": "mock"})
    return replace(settings, modbus=modbus, opcua=opcua, gpio=gpio)


def build_endpoints(
    settings: FieldbusSettings, *, sim: bool = False, pin_factory: Any = None, clock_sync: Any = None
) -> list[FieldbusEndpoint]:
    """One endpoint per enabled connection, in start order (PLC first, then SCADA, then inputs)."""
    endpoints: list[FieldbusEndpoint] = []
    if settings.modbus.mode == "server":
        from edge.fieldbus.modbus_server import ModbusServer

        endpoints.append(ModbusServer(settings.modbus, clock_sync=clock_sync))
    elif settings.modbus.mode == "client":
        from edge.fieldbus.modbus_client import ModbusClient

        endpoints.append(ModbusClient(settings.modbus))
    if settings.opcua.enabled:
        from edge.fieldbus.opcua_server import OpcUaServer

        endpoints.append(
            OpcUaServer(
                settings.opcua,
                settings.station_name,
                settings.state_dir,
                sim=sim,
                journal_path=settings.journal_path,
            )
        )
    if settings.gpio.wired():
        from edge.fieldbus.gpio import GpioInputs

        endpoints.append(GpioInputs(settings.gpio, pin_factory=pin_factory))
    return endpoints


def build_hub(
    settings: FieldbusSettings, *, sim: bool = False, pin_factory: Any = None, clock_sync: Any = None
) -> FieldbusHub:
    """The `Fieldbus` the controller holds (apply `sim_config` first for the simulated station);
    ``clock_sync`` (an `edge.clock.ClockSync`) defaults to the kernel's."""
    return FieldbusHub(build_endpoints(settings, sim=sim, pin_factory=pin_factory, clock_sync=clock_sync))
