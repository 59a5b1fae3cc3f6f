"""Build the configured fieldbus endpoints by name, importing each driver only when it is used
(a laptop running --sim needs neither lgpio nor a PLC)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from edge.config import StationConfig
from edge.fieldbus.base import FieldbusEndpoint, FieldbusHub


def sim_config(cfg: StationConfig) -> StationConfig:
    """The simulated station's overrides: loopback only, mock pins, None policy and auto-trust on."""
    modbus = cfg.modbus.model_copy(update={"bind_host": "127.0.0.1"})
    opcua = cfg.opcua.model_copy(
        update={"bind_host": "127.0.0.1", "allow_none_policy": True, "auto_trust_clients": True}
    )
    gpio = cfg.gpio.model_copy(update={"pin_factory": "mock"})
    return cfg.model_copy(update={"modbus": modbus, "opcua": opcua, "gpio": gpio})


def build_endpoints(
    cfg: StationConfig, *, sim: bool = False, pin_factory: Any = None
) -> list[FieldbusEndpoint]:
    """One endpoint per enabled connection, in start order (PLC first, then SCADA, then inputs)."""
    endpoints: list[FieldbusEndpoint] = []
    if cfg.modbus.mode == "server":
        from edge.fieldbus.modbus_server import ModbusServer

        endpoints.append(ModbusServer(cfg.modbus))
    elif cfg.modbus.mode == "client":
        from edge.fieldbus.modbus_client import ModbusClient

        endpoints.append(ModbusClient(cfg.modbus))
    if cfg.opcua.enabled:
        from edge.fieldbus.opcua_server import OpcUaServer

        endpoints.append(OpcUaServer(cfg.opcua, cfg.station.name, Path(cfg.station.state_dir), sim=sim))
    if cfg.gpio.wired():
        from edge.fieldbus.gpio import GpioInputs

        endpoints.append(GpioInputs(cfg.gpio, pin_factory=pin_factory))
    return endpoints


def build_hub(cfg: StationConfig, *, sim: bool = False, pin_factory: Any = None) -> FieldbusHub:
    """The `Fieldbus` the controller holds (apply `sim_config` first for the simulated station)."""
    return FieldbusHub(build_endpoints(cfg, sim=sim, pin_factory=pin_factory))
