"""edge.fleet.mosquitto: a real broker, round trips through `open_client`, persistence, TLS, logins."""

from __future__ import annotations

import base64
import dataclasses
import socket
import ssl
import stat
import subprocess
import time
from pathlib import Path

import aiomqtt
import anyio
import pytest

from edge.errors import EdgeError
from edge.fleet import mosquitto as mq
from edge.fleet.config import BrokerSettings
from edge.fleet.mosquitto import (
    BrokerError,
    BrokerNotInstalled,
    Mosquitto,
    TlsFiles,
    find_mosquitto,
    find_mosquitto_passwd,
    hash_password,
    make_test_ca,
)
from edge.fleet.mqtt import MqttError, open_client
from tests.fleet.conftest import STATION_PASSWORD, STATION_USER, require_mosquitto

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]


def client(settings: BrokerSettings, name: str, **kwargs: object) -> aiomqtt.Client:
    return open_client(settings, identifier=name, keepalive_s=10, timeout_s=2.0, **kwargs)  # type: ignore[arg-type]


async def first_message(c: aiomqtt.Client, timeout_s: float = 2.0) -> aiomqtt.Message | None:
    with anyio.move_on_after(timeout_s):
        async for message in c.messages:
            return message
    return None


async def retained(settings: BrokerSettings, topic: str, timeout_s: float = 0.5) -> bytes | None:
    async with client(settings, "reader") as c:
        await c.subscribe(topic, qos=1)
        message = await first_message(c, timeout_s)
    return None if message is None else bytes(message.payload)  # type: ignore[arg-type]


async def publish_retained(settings: BrokerSettings, topic: str, payload: bytes) -> None:
    async with client(settings, "writer") as c:
        await c.publish(topic, payload, qos=1, retain=True)


async def test_qos1_round_trip(broker: Mosquitto) -> None:
    settings = broker.broker_settings()
    async with client(settings, "sub") as sub, client(settings, "pub") as pub:
        await sub.subscribe("spBv1.0/test/#", qos=1)
        await pub.publish("spBv1.0/test/NDATA/n1", b"\x00\x01", qos=1)
        message = await first_message(sub)
    assert message is not None
    assert str(message.topic) == "spBv1.0/test/NDATA/n1"
    assert message.payload == b"\x00\x01"
    assert message.qos == 1


async def test_retained_message_survives_stop_and_start(broker: Mosquitto) -> None:
    settings = broker.broker_settings()
    port = broker.port
    await publish_retained(settings, "state/host", b"ONLINE")
    broker.stop()
    assert not broker.running
    broker.start()
    assert broker.running and broker.port == port
    assert await retained(settings, "state/host") == b"ONLINE"


async def test_kill_then_restart_on_the_same_port(broker: Mosquitto) -> None:
    settings = broker.broker_settings()
    port = broker.port
    async with client(settings, "node") as c:
        broker.kill()
        assert not broker.running
        with pytest.raises(MqttError):
            await first_message(c)
    broker.restart()
    assert broker.running and broker.port == port
    async with client(settings, "node") as c:
        await c.publish("after/restart", b"1", qos=1)


async def test_sigkill_loses_what_was_not_autosaved(tmp_path: Path) -> None:
    require_mosquitto()
    with Mosquitto(tmp_path, autosave_interval_s=3600) as broker:
        settings = broker.broker_settings()
        await publish_retained(settings, "state/host", b"ONLINE")
        broker.kill()
        broker.restart()
        assert await retained(settings, "state/host") is None


async def test_sigkill_keeps_what_was_autosaved(broker: Mosquitto) -> None:
    settings = broker.broker_settings()
    db = broker.workdir / "mosquitto.db"
    await publish_retained(settings, "state/host", b"ONLINE")
    published = time.time_ns()
    deadline = time.monotonic() + 3.0  # autosave_interval 1 s: mosquitto saves within about 2 s
    while not (db.exists() and db.stat().st_mtime_ns > published):
        assert time.monotonic() < deadline, "mosquitto did not autosave within 3 s"
        await anyio.sleep(0.05)
    broker.kill()
    broker.restart()
    assert await retained(settings, "state/host") == b"ONLINE"


async def test_takeover_publishes_the_will_of_a_clean_session(broker: Mosquitto) -> None:
    """Mosquitto 2.0 sends the old connection's will when its client id connects again (unless both
    the old and the new session are persistent, clean_session false)."""
    settings = broker.broker_settings()
    will = aiomqtt.Will("will/node", b"dead", qos=1)
    async with client(settings, "watcher") as watcher:
        await watcher.subscribe("will/#", qos=1)
        async with client(settings, "node", will=will) as old, client(settings, "node"):
            message = await first_message(watcher)
            with pytest.raises(MqttError):  # the old connection was closed by the broker
                await first_message(old)
    assert message is not None and message.payload == b"dead"


async def test_takeover_of_a_persistent_session_keeps_the_will(broker: Mosquitto) -> None:
    settings = broker.broker_settings()
    will = aiomqtt.Will("will/node", b"dead", qos=1)
    async with client(settings, "watcher") as watcher:
        await watcher.subscribe("will/#", qos=1)
        async with (
            client(settings, "node", will=will, clean_session=False) as old,
            client(settings, "node", clean_session=False),
        ):
            with pytest.raises(MqttError):
                await first_message(old)
            assert await first_message(watcher, 0.5) is None


def test_url_settings_and_repr(broker: Mosquitto) -> None:
    assert broker.url == f"mqtt://127.0.0.1:{broker.port}"
    assert broker.broker_settings("u", "p") == BrokerSettings("127.0.0.1", broker.port, False, None, "u", "p")
    assert f"mqtt://127.0.0.1:{broker.port} running pid {broker.pid}" in repr(broker)
    conf = broker.conf_path.read_text()
    assert f"listener {broker.port} 127.0.0.1" in conf
    assert "allow_anonymous true" in conf and "max_queued_messages 100000" in conf
    broker.stop()
    assert "stopped" in repr(broker) and broker.pid is None
    broker.stop()  # twice is fine
    broker.kill()


def test_a_port_already_listening_is_refused(broker: Mosquitto, tmp_path: Path) -> None:
    other = Mosquitto(tmp_path / "second", port=broker.port)
    with pytest.raises(BrokerError, match=rf"127\.0\.0\.1:{broker.port}: something is already listening"):
        other.start()
    assert not other.running


def test_a_port_taken_shows_mosquittos_own_error(tmp_path: Path) -> None:
    require_mosquitto()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))  # bound, not listening: only mosquitto's bind() finds out
        broker = Mosquitto(tmp_path, port=s.getsockname()[1])
        with pytest.raises(
            BrokerError, match=r"exited at start \(status 1\).*Address already in use"
        ) as info:
            broker.start()
    assert "should not be run as root" not in str(info.value)
    assert not broker.running


def test_a_missing_binary_says_how_to_install_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.setattr(mq, "SYSTEM_DIRS", ())
    with pytest.raises(BrokerNotInstalled, match=r"apt-get install -y mosquitto") as info:
        find_mosquitto()
    assert isinstance(info.value, EdgeError)
    with pytest.raises(BrokerNotInstalled):
        Mosquitto(tmp_path)
    assert find_mosquitto_passwd() is None


def test_bad_settings_are_named(tmp_path: Path, test_ca: TlsFiles) -> None:
    require_mosquitto()
    with pytest.raises(BrokerError, match=r"port 70000: not a TCP port"):
        Mosquitto(tmp_path, port=70000)
    with pytest.raises(BrokerError, match=r"user name 'a:b'"):
        Mosquitto(tmp_path, passwords={"a:b": "x"})
    with pytest.raises(BrokerError, match=r"TLS key .*nope.key: no such file"):
        Mosquitto(tmp_path, tls=dataclasses.replace(test_ca, key=tmp_path / "nope.key"))
    with pytest.raises(BrokerError, match=r"cannot name paths with spaces"):
        Mosquitto(tmp_path / "a b")


# --- TLS and logins ---------------------------------------------------------------------------------


async def test_tls_with_the_right_password_round_trips(tls_broker: Mosquitto) -> None:
    assert tls_broker.url.startswith("mqtts://127.0.0.1:")
    settings = tls_broker.broker_settings(STATION_USER, tls_broker.passwords[STATION_USER])
    assert tls_broker.passwords == {STATION_USER: STATION_PASSWORD}
    async with client(settings, "sub") as sub, client(settings, "pub") as pub:
        await sub.subscribe("t/#", qos=1)
        await pub.publish("t/1", b"over tls", qos=1)
        message = await first_message(sub)
    assert message is not None and message.payload == b"over tls"


async def test_tls_verifies_localhost_too(tls_broker: Mosquitto) -> None:
    settings = dataclasses.replace(
        tls_broker.broker_settings(STATION_USER, STATION_PASSWORD), host="localhost"
    )
    async with client(settings, "by-name") as c:
        await c.publish("t/1", b"1", qos=1)


async def test_a_wrong_password_is_refused(tls_broker: Mosquitto) -> None:
    with pytest.raises(aiomqtt.MqttCodeError, match="Not authorized"):
        async with client(tls_broker.broker_settings(STATION_USER, "wrong"), "intruder"):
            pass


async def test_anonymous_is_refused(tls_broker: Mosquitto) -> None:
    with pytest.raises(aiomqtt.MqttCodeError, match="Not authorized"):
        async with client(tls_broker.broker_settings(), "anonymous"):
            pass


async def test_another_ca_fails_certificate_verification(tls_broker: Mosquitto, tmp_path: Path) -> None:
    other = make_test_ca(tmp_path / "other-ca")
    settings = dataclasses.replace(
        tls_broker.broker_settings(STATION_USER, STATION_PASSWORD), ca_file=str(other.ca_cert)
    )
    with pytest.raises(MqttError, match="CERTIFICATE_VERIFY_FAILED"):
        async with client(settings, "wrong-ca"):
            pass


async def test_plain_mqtt_to_the_tls_port_fails(tls_broker: Mosquitto) -> None:
    settings = dataclasses.replace(
        tls_broker.broker_settings(STATION_USER, STATION_PASSWORD), tls=False, ca_file=None
    )
    with pytest.raises(MqttError):
        async with open_client(settings, identifier="plain", keepalive_s=10, timeout_s=0.5):
            pass


def test_the_test_ca_verifies_127_0_0_1_with_python_ssl(test_ca: TlsFiles, tls_broker: Mosquitto) -> None:
    ctx = ssl.create_default_context(cafile=str(test_ca.ca_cert))
    assert ctx.check_hostname
    with (
        socket.create_connection(("127.0.0.1", tls_broker.port), timeout=2) as raw,
        ctx.wrap_socket(raw, server_hostname="127.0.0.1") as tls,
    ):
        assert tls.version() in ("TLSv1.2", "TLSv1.3")
    for key in (test_ca.key, test_ca.ca_key):
        assert key is not None and stat.S_IMODE(key.stat().st_mode) == 0o600


async def test_password_file_written_without_mosquitto_passwd(
    tmp_path: Path, test_ca: TlsFiles, monkeypatch: pytest.MonkeyPatch
) -> None:
    require_mosquitto()
    monkeypatch.setattr(mq, "find_mosquitto_passwd", lambda: None)
    with Mosquitto(tmp_path, tls=test_ca, passwords={"host": "h0st-pw", STATION_USER: "s"}) as broker:
        assert stat.S_IMODE(broker.password_path.stat().st_mode) == 0o600
        lines = broker.password_path.read_text().splitlines()
        assert [line.split(":")[0] for line in lines] == ["host", STATION_USER]
        assert all(line.split(":", 1)[1].startswith("$7$101$") for line in lines)
        async with client(broker.broker_settings("host", "h0st-pw"), "host"):
            pass
        with pytest.raises(aiomqtt.MqttCodeError, match="Not authorized"):
            async with client(broker.broker_settings("host", "s"), "host"):
                pass


def test_hash_password_matches_a_line_mosquitto_passwd_2_0_11_wrote() -> None:
    stored = (
        "$7$101$ShglNTm+WffSz+Nl$"
        "XXhoN7EgQDO47EKjiA1IcJc77j0bZaDd97CtWZi4lkjUPK2wcO53IZCDSAG3w1WzT+1s8TbAujOvVaA8kemaPA=="
    )
    salt = base64.b64decode(stored.split("$")[3])
    assert hash_password("s3cret", salt=salt) == stored
    assert hash_password("s3cret") != hash_password("s3cret")  # a fresh salt each time


def test_hash_password_matches_mosquitto_passwd(tmp_path: Path) -> None:
    tool = find_mosquitto_passwd()
    if tool is None:
        require_mosquitto()
        pytest.skip("mosquitto_passwd is not installed")
    path = tmp_path / "pw"
    subprocess.run([str(tool), "-c", "-b", str(path), "u", "sekret"], check=True, capture_output=True)
    user, stored = path.read_text().strip().split(":", 1)
    _, _, iterations, salt, _ = stored.split("$")
    assert user == "u"
    assert hash_password("sekret", salt=base64.b64decode(salt), iterations=int(iterations)) == stored
