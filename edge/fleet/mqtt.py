"""One way to open an MQTT connection for both ends of the fleet (aiomqtt over paho-mqtt 2).

MQTT 3.1.1, as Sparkplug B 3.0 requires of every client; QoS 1 for everything that matters.  TLS
verifies the broker's certificate and name with our own `ssl.SSLContext` (`BrokerSettings.ssl_context`).
"""

from __future__ import annotations

import aiomqtt

from edge.fleet.config import BrokerSettings

MqttError = aiomqtt.MqttError


def open_client(
    broker: BrokerSettings,
    *,
    identifier: str,
    keepalive_s: int,
    will: aiomqtt.Will | None = None,
    clean_session: bool = True,
    timeout_s: float = 5.0,
    max_inflight: int = 20,
) -> aiomqtt.Client:
    """A client for ``broker`` (not connected: ``async with`` it), MQTT 3.1.1."""
    return aiomqtt.Client(
        broker.host,
        broker.port,
        username=broker.username,
        password=broker.password,
        identifier=identifier,
        protocol=aiomqtt.ProtocolVersion.V311,
        will=will,
        clean_session=clean_session,
        keepalive=keepalive_s,
        timeout=timeout_s,
        tls_context=broker.ssl_context(),
        max_inflight_messages=max_inflight,
    )


__all__ = ["MqttError", "open_client"]
