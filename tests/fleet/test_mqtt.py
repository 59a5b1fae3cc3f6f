"""`edge.fleet.mqtt`'s publish and subscribe keep a cancellation that arrives with the broker's
acknowledgement, and turn a missing acknowledgement into `MqttError`.

The stand-in client waits for its acknowledgement through aiomqtt's own `Client._wait_for`, the
library code whose `asyncio.wait_for` loses such a cancellation on Python 3.11.
"""

from __future__ import annotations

import asyncio
import sys
from typing import Any, cast

import aiomqtt
import pytest

from edge.fleet.mqtt import MqttError, publish, subscribe

pytestmark = pytest.mark.anyio


class AckedLater:
    """The part of `aiomqtt.Client` the helpers use: an acknowledgement the test gives."""

    timeout = 5.0  # aiomqtt's `Client.timeout`, the default of every call

    def __init__(self) -> None:
        self.ack = asyncio.Event()
        self.calls: list[tuple[str, dict[str, Any]]] = []

    async def publish(self, topic: str, payload: bytes, **kwargs: Any) -> None:
        self.calls.append((topic, kwargs))
        await aiomqtt.Client._wait_for(cast(aiomqtt.Client, self), self.ack.wait(), kwargs.get("timeout"))

    async def subscribe(self, topic: str, **kwargs: Any) -> None:
        self.calls.append((topic, kwargs))
        await aiomqtt.Client._wait_for(cast(aiomqtt.Client, self), self.ack.wait(), kwargs.get("timeout"))


def _client(fake: AckedLater) -> aiomqtt.Client:
    return cast(aiomqtt.Client, fake)


@pytest.mark.parametrize("call", ["publish", "subscribe"])
async def test_a_cancellation_that_arrives_with_the_ack_is_kept(call: str) -> None:
    fake = AckedLater()
    if call == "publish":
        task = asyncio.ensure_future(publish(_client(fake), "spBv1.0/g/NDATA/n", b"x", qos=1))
    else:
        task = asyncio.ensure_future(subscribe(_client(fake), "spBv1.0/g/NCMD/n", qos=1))
    await asyncio.sleep(0.01)  # waiting for the acknowledgement
    fake.ack.set()
    task.cancel()  # in the same step: the acknowledgement's wake-up runs first
    with pytest.raises(asyncio.CancelledError):
        await task
    assert task.cancelled()


async def test_the_library_call_alone_loses_that_cancellation() -> None:
    """What the helpers work around (Python 3.11): if this starts failing, aiomqtt or asyncio fixed it."""
    fake = AckedLater()
    task = asyncio.ensure_future(fake.publish("t", b"x", qos=1))
    await asyncio.sleep(0.01)
    fake.ack.set()
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    if sys.version_info < (3, 12):
        assert not task.cancelled(), "aiomqtt's wait_for kept the cancellation"


async def test_no_acknowledgement_is_an_mqtt_error_naming_the_topic() -> None:
    fake = AckedLater()
    with pytest.raises(MqttError, match=r"publish to a/b: not acknowledged within 0.05 s"):
        await publish(_client(fake), "a/b", b"x", qos=1, timeout_s=0.05)
    with pytest.raises(MqttError, match=r"subscribe to a/#: not acknowledged within 0.05 s"):
        await subscribe(_client(fake), "a/#", qos=1, timeout_s=0.05)


async def test_the_call_reaches_the_client_with_its_options() -> None:
    fake = AckedLater()
    fake.ack.set()
    await publish(_client(fake), "a/b", b"x", qos=1, retain=True)
    topic, kwargs = fake.calls[0]
    assert (topic, kwargs["qos"], kwargs["retain"]) == ("a/b", 1, True)
    assert kwargs["timeout"] == float("inf")  # aiomqtt then awaits without wait_for
