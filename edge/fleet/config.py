"""The ``[sparkplug]`` config section and the broker address both ends of the fleet share.

A station is a Sparkplug B edge node when ``[sparkplug] enabled = true``; `edge fleet watch` (the
primary host) takes the same broker settings from its command line (`BrokerSettings`).
"""

from __future__ import annotations

import re
import ssl
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote, urlsplit

from pydantic import Field, field_validator, model_validator

from edge.config_base import Section, unit
from edge.errors import ConfigError

#: Sparkplug ids are MQTT topic levels: no separators or wildcards (spec 3.0, 4.1.1).
_ID = re.compile(r"^[^/+#\s]+$")


def check_id(value: str, what: str) -> str:
    """``value`` if it can be a Sparkplug group, node, device or host id; else a ValueError naming it."""
    if not _ID.match(value):
        raise ValueError(f"{what} {value!r} must be non-empty with no '/', '+', '#' or spaces")
    return value


@dataclass(frozen=True)
class BrokerSettings:
    """Where the MQTT broker is and how to log in: parsed from ``mqtt://`` / ``mqtts://`` URLs."""

    host: str
    port: int
    tls: bool
    ca_file: str | None = None
    username: str | None = None
    password: str | None = None

    @property
    def url(self) -> str:
        """The URL without credentials (for logs and status)."""
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    def ssl_context(self) -> ssl.SSLContext | None:
        """The TLS context for ``mqtts://``: the peer is verified against ``ca_file`` (or the system's
        CAs) and its name checked; None for plain ``mqtt://``."""
        if not self.tls:
            return None
        try:
            ctx = ssl.create_default_context(cafile=self.ca_file)
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError(f"sparkplug.ca_file {self.ca_file!r}: cannot load it ({exc})") from None
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        return ctx


def parse_broker(
    url: str,
    *,
    ca_file: str | None = None,
    username: str | None = None,
    password: str | None = None,
    what: str = "broker",
) -> BrokerSettings:
    """`BrokerSettings` from ``mqtt://[user[:password]@]host[:port]`` or ``mqtts://...``; the keyword
    credentials win over the URL's.  A `ConfigError` names ``what`` and the fault."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise ConfigError(f"{what} {url!r}: {exc}") from None
    if parts.scheme not in ("mqtt", "mqtts"):
        raise ConfigError(f"{what} {url!r}: the scheme must be mqtt:// or mqtts://")
    if not parts.hostname:
        raise ConfigError(f"{what} {url!r}: no host")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ConfigError(f"{what} {url!r}: a broker URL has no path or query")
    tls = parts.scheme == "mqtts"
    if ca_file is not None and not tls:
        raise ConfigError(f"{what} {url!r}: a CA file is given, but mqtt:// does not use TLS (use mqtts://)")
    if ca_file is not None and not Path(ca_file).is_file():
        raise ConfigError(f"{what}: CA file {ca_file!r} does not exist")
    return BrokerSettings(
        host=parts.hostname,
        port=port if port is not None else (8883 if tls else 1883),
        tls=tls,
        ca_file=ca_file,
        username=username if username is not None else (unquote(parts.username) if parts.username else None),
        password=password if password is not None else (unquote(parts.password) if parts.password else None),
    )


class SparkplugSection(Section):
    """The station as a Sparkplug B edge node (off by default); see docs/fleet.md."""

    enabled: bool = Field(False, description="Publish results and status to the MQTT broker")
    broker: str = Field(
        "mqtt://127.0.0.1:1883", min_length=1, description="Broker URL: mqtt://host:port or mqtts://host:port"
    )
    ca_file: str | None = Field(
        None, description="CA certificate (PEM) the broker's certificate is verified against (mqtts://)"
    )
    username: str | None = Field(None, min_length=1, description="Broker user name")
    password: str | None = Field(None, description="Broker password (or password_file)")
    password_file: str | None = Field(None, description="File holding the broker password (one line)")
    group_id: str = Field("warehouse", description="Sparkplug group id (the line or the site)")
    edge_node_id: str | None = Field(None, description="Sparkplug edge node id (default: [station] name)")
    primary_host_id: str | None = Field(
        None,
        description="The primary host's id: results are held in the journal while its STATE is offline",
    )
    device_id: str = Field("Rig", description="Sparkplug device id of the camera rig")
    keepalive_s: int = Field(
        15, ge=5, le=600, json_schema_extra=unit("s"), description="MQTT keep-alive (NDEATH after 1.5x)"
    )
    reconnect_initial_s: float = Field(
        0.5, gt=0.0, le=60.0, json_schema_extra=unit("s"), description="First reconnect delay"
    )
    reconnect_max_s: float = Field(
        10.0, gt=0.0, le=600.0, json_schema_extra=unit("s"), description="Longest reconnect delay"
    )
    resend_last: int = Field(
        8,
        ge=0,
        le=1000,
        description="Results re-sent as historical at every birth (a broker that died held them in memory)",
    )
    max_inflight: int = Field(
        16, ge=1, le=1000, description="Store-and-forward: results published before their PUBACKs return"
    )

    @field_validator("group_id", "device_id")
    @classmethod
    def _ids(cls, v: str) -> str:
        return check_id(v, "id")

    @field_validator("edge_node_id", "primary_host_id")
    @classmethod
    def _optional_ids(cls, v: str | None) -> str | None:
        return None if v is None else check_id(v, "id")

    @model_validator(mode="after")
    def _broker(self) -> SparkplugSection:
        if self.password is not None and self.password_file is not None:
            raise ValueError("give password or password_file, not both")
        if self.password_file is not None and self.username is None:
            raise ValueError("password_file is given without a username")
        try:
            parse_broker(self.broker, what="sparkplug.broker")
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        if self.ca_file is not None and not self.broker.startswith("mqtts://"):
            raise ValueError("ca_file is given, but the broker URL is not mqtts://")
        return self


@dataclass(frozen=True)
class SparkplugSettings:
    """What the edge node runs on: the section resolved against the station's name."""

    broker: BrokerSettings
    group_id: str
    edge_node_id: str
    device_id: str
    primary_host_id: str | None
    keepalive_s: int
    reconnect_initial_s: float
    reconnect_max_s: float
    resend_last: int
    max_inflight: int


def sparkplug_settings(section: SparkplugSection, station_name: str) -> SparkplugSettings:
    """The edge node's settings; a `ConfigError` when the password file or CA cannot be read, or the
    station name cannot be a Sparkplug id."""
    password = section.password
    if section.password_file is not None:
        try:
            password = Path(section.password_file).read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise ConfigError(f"sparkplug.password_file {section.password_file!r}: {exc.strerror}") from None
    node = section.edge_node_id or station_name
    try:
        check_id(node, "sparkplug.edge_node_id (default: station.name)")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    broker = parse_broker(
        section.broker,
        ca_file=section.ca_file,
        username=section.username,
        password=password,
        what="sparkplug.broker",
    )
    return SparkplugSettings(
        broker=broker,
        group_id=section.group_id,
        edge_node_id=node,
        device_id=section.device_id,
        primary_host_id=section.primary_host_id,
        keepalive_s=section.keepalive_s,
        reconnect_initial_s=section.reconnect_initial_s,
        reconnect_max_s=section.reconnect_max_s,
        resend_last=section.resend_last,
        max_inflight=section.max_inflight,
    )


__all__ = [
    "BrokerSettings",
    "SparkplugSection",
    "SparkplugSettings",
    "check_id",
    "parse_broker",
    "sparkplug_settings",
]
