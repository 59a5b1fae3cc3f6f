"""The [sparkplug] section and broker URLs: every mistake named."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from edge.errors import ConfigError
from edge.fleet.config import SparkplugSection, parse_broker, sparkplug_settings


def test_it_is_off_by_default_and_names_the_node_after_the_station() -> None:
    section = SparkplugSection()
    assert not section.enabled
    s = sparkplug_settings(section, "line-7")
    assert (s.group_id, s.edge_node_id, s.device_id, s.primary_host_id) == (
        "warehouse",
        "line-7",
        "Rig",
        None,
    )
    assert s.broker.url == "mqtt://127.0.0.1:1883" and s.broker.ssl_context() is None


def test_broker_urls() -> None:
    b = parse_broker("mqtts://user:p%40ss@broker.plant:8884")
    assert (b.host, b.port, b.tls, b.username, b.password) == ("broker.plant", 8884, True, "user", "p@ss")
    assert b.url == "mqtts://broker.plant:8884", "no credentials in what is logged"
    assert parse_broker("mqtts://h").port == 8883 and parse_broker("mqtt://h").port == 1883


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("http://h:1883", "the scheme must be mqtt:// or mqtts://"),
        ("mqtt://", "no host"),
        ("mqtt://h:99999", "out of range"),
        ("mqtt://h/topic", "no path or query"),
        ("h:1883", "the scheme must be"),
    ],
)
def test_a_bad_broker_url_is_named(url: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_broker(url, what="--broker")


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"group_id": "plant/1"}, "must be non-empty with no '/', '\\+', '#'"),
        ({"edge_node_id": "line+1"}, "must be non-empty"),
        ({"primary_host_id": "scada #1"}, "must be non-empty"),
        ({"broker": "tcp://h"}, "sparkplug.broker 'tcp://h': the scheme must be"),
        ({"ca_file": "/x.pem"}, "ca_file is given, but the broker URL is not mqtts://"),
        ({"password": "a", "password_file": "/p", "username": "u"}, "password or password_file, not both"),
        ({"password_file": "/p"}, "password_file is given without a username"),
        (
            {"reconnect_initial_s": 20.0, "reconnect_max_s": 5.0},
            "reconnect_initial_s 20 s must not exceed reconnect_max_s 5 s",
        ),
        ({"unknown": 1}, "Extra inputs are not permitted"),
    ],
)
def test_a_bad_section_is_refused_naming_the_key(fields: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        SparkplugSection.model_validate({"enabled": True, **fields})


def test_the_password_file_and_ca_file_are_read_or_named(tmp_path: Path) -> None:
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    s = sparkplug_settings(SparkplugSection(username="station", password_file=str(pw)), "n")
    assert s.broker.password == "s3cret"
    with pytest.raises(ConfigError, match=r"sparkplug\.password_file '.*missing': No such file"):
        sparkplug_settings(SparkplugSection(username="u", password_file=str(tmp_path / "missing")), "n")
    section = SparkplugSection(broker="mqtts://h", ca_file=str(tmp_path / "ca.pem"))
    with pytest.raises(ConfigError, match=r"CA file '.*ca\.pem' does not exist"):
        sparkplug_settings(section, "n")
    bad_ca = tmp_path / "bad.pem"
    bad_ca.write_text("not a certificate")
    broker = sparkplug_settings(SparkplugSection(broker="mqtts://h", ca_file=str(bad_ca)), "n").broker
    with pytest.raises(ConfigError, match=r"sparkplug\.ca_file '.*bad\.pem': cannot load it"):
        broker.ssl_context()


def test_a_station_name_that_cannot_be_a_node_id_is_named() -> None:
    with pytest.raises(ConfigError, match=r"sparkplug.edge_node_id \(default: station.name\) 'line 1'"):
        sparkplug_settings(SparkplugSection(), "line 1")
