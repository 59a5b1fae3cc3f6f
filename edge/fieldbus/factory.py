"""Build the configured fieldbus endpoints by name, importing each driver only when it is used
(a laptop running --sim needs neither lgpio nor a PLC)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from edge.clock import Clock, MonotonicClock, hold_time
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
    settings: FieldbusSettings,
    *,
    sim: bool = False,
    pin_factory: Any = None,
    clock_sync: Any = None,
    clock: Clock | None = None,
) -> list[FieldbusEndpoint]:
    """One endpoint per enabled connection, in start order (PLC first, then SCADA, then inputs).
    ``clock``: the station's, held still while an endpoint on its own thread works (virtual time)."""
    endpoints: list[FieldbusEndpoint] = []
    if settings.modbus.mode == "server":
        from edge.fieldbus.modbus_server import ModbusServer

        endpoints.append(ModbusServer(settings.modbus, clock_sync=clock_sync))
    elif settings.modbus.mode == "client":
        from edge.fieldbus.modbus_client import ModbusClient

        endpoints.append(ModbusClient(settings.modbus))
    if settings.opcua.enabled:
        endpoints.append(_opcua_endpoint(settings, sim, clock or MonotonicClock()))
    if settings.gpio.wired():
        from edge.fieldbus.gpio import GpioInputs

        endpoints.append(GpioInputs(settings.gpio, pin_factory=pin_factory))
    return endpoints


def _opcua_endpoint(settings: FieldbusSettings, sim: bool, clock: Clock) -> FieldbusEndpoint:
    """The OPC UA server off the loop that answers the PLC: a storm of SCADA logins must not delay
    Modbus.  In a process of its own by default; on a thread of the station's (`opcua.isolation`)."""
    kwargs: dict[str, Any] = dict(
        cfg=settings.opcua,
        station_name=settings.station_name,
        state_dir=settings.state_dir,
        sim=sim,
        journal_path=settings.journal_path,
    )
    hold = lambda: hold_time(clock)  # noqa: E731 (real time cannot be held: nothing to do then)
    if settings.opcua.isolation == "process":
        from edge.fieldbus.process import ProcessEndpoint

        return ProcessEndpoint(
            "edge.fieldbus.opcua_server:OpcUaServer", kwargs, name="opcua", hold=hold,
            nice=settings.opcua.process_nice,
        )  # fmt: skip
    from edge.fieldbus.opcua_server import OpcUaServer
    from edge.fieldbus.threaded import ThreadedEndpoint

    return ThreadedEndpoint(OpcUaServer(**kwargs), hold=hold)


def build_hub(
    settings: FieldbusSettings,
    *,
    sim: bool = False,
    pin_factory: Any = None,
    clock_sync: Any = None,
    clock: Clock | None = None,
) -> FieldbusHub:
    """The `Fieldbus` the controller holds (apply `sim_config` first for the simulated station);
    ``clock_sync`` (an `edge.clock.ClockSync`) defaults to the kernel's; ``clock`` is the station's."""
    endpoints = build_endpoints(
        settings, sim=sim, pin_factory=pin_factory, clock_sync=clock_sync, clock=clock
    )
    return FieldbusHub(endpoints)
