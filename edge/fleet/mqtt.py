"""One way to open an MQTT connection for both ends of the fleet (aiomqtt over paho-mqtt 2).

MQTT 3.1.1, as Sparkplug B 3.0 requires of every client; QoS 1 for everything that matters.  TLS
verifies the broker's certificate and name with our own `ssl.SSLContext` (`BrokerSettings.ssl_context`).
"""

from __future__ import annotations

import asyncio
import math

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


#: How long a QoS 1 publish or a subscribe waits for the broker's acknowledgement.
ACK_TIMEOUT_S = 5.0


async def publish(
    client: aiomqtt.Client,
    topic: str,
    payload: bytes,
    *,
    qos: int,
    retain: bool = False,
    timeout_s: float = ACK_TIMEOUT_S,
) -> None:
    """``client.publish`` under `asyncio.timeout`; `MqttError` when the broker does not acknowledge.

    aiomqtt's own timeout is `asyncio.wait_for`, which on Python 3.11 returns normally when the
    acknowledgement and a cancellation of the caller arrive together: the cancellation is lost, and a
    task being stopped runs on (a demo's Sparkplug actor then waited for ever, and the station's
    shutdown with it).  Given ``math.inf``, aiomqtt awaits the acknowledgement directly.
    """
    try:
        async with asyncio.timeout(timeout_s):
            await client.publish(topic, payload, qos=qos, retain=retain, timeout=math.inf)
    except TimeoutError:
        raise MqttError(f"publish to {topic}: not acknowledged within {timeout_s:g} s") from None


async def subscribe(
    client: aiomqtt.Client, topic: str, *, qos: int, timeout_s: float = ACK_TIMEOUT_S
) -> None:
    """``client.subscribe`` under `asyncio.timeout`, for the reason `publish` gives."""
    try:
        async with asyncio.timeout(timeout_s):
            await client.subscribe(topic, qos=qos, timeout=math.inf)
    except TimeoutError:
        raise MqttError(f"subscribe to {topic}: not acknowledged within {timeout_s:g} s") from None


__all__ = ["ACK_TIMEOUT_S", "MqttError", "open_client", "publish", "subscribe"]
