"""The `[modbus]` and `[opcua]` config sections: how the station talks to the plant (`[gpio]` is in
`edge.gpio.config`)."""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from edge.config_base import Section, unit
from edge.gpio.config import GpioSection

WordOrder = Literal["ABCD", "CDAB"]


def _ip_literal(value: str, what: str) -> str:
    try:
        ipaddress.ip_address(value)
    except ValueError:
        raise ValueError(f"{what} {value!r} is not an IP address (use e.g. 127.0.0.1)") from None
    return value


class ModbusClientSection(Section):
    """Client mode: the edge writes its results into the PLC's own registers."""

    plc_host: str = Field("127.0.0.1", min_length=1, description="PLC address")
    plc_port: int = Field(502, ge=1, le=65535, description="PLC Modbus TCP port")
    unit_id: int = Field(1, ge=0, le=255, description="PLC unit identifier")
    result_address: int = Field(
        0, ge=0, le=65535, description="First PLC holding register of the result block (0-based)"
    )
    command_address: int = Field(
        100, ge=0, le=65535, description="First PLC holding register of the command block (0-based)"
    )
    poll_interval_s: float = Field(
        0.1, gt=0.0, le=10.0, json_schema_extra=unit("s"), description="Poll period"
    )
    timeout_s: float = Field(1.0, gt=0.0, le=30.0, json_schema_extra=unit("s"), description="Request timeout")
    backoff_initial_s: float = Field(
        0.5, gt=0.0, le=60.0, json_schema_extra=unit("s"), description="First reconnect delay"
    )
    backoff_max_s: float = Field(
        30.0, gt=0.0, le=600.0, json_schema_extra=unit("s"), description="Longest reconnect delay"
    )

    @model_validator(mode="after")
    def _blocks_fit(self) -> ModbusClientSection:
        from edge.fieldbus.registers import COMMAND_BLOCK_COUNT, RESULT_BLOCK_COUNT

        if self.result_address + RESULT_BLOCK_COUNT > 65536:
            raise ValueError(
                f"result block ({RESULT_BLOCK_COUNT} registers) does not fit above result_address"
            )
        if self.command_address + COMMAND_BLOCK_COUNT > 65536:
            raise ValueError(
                f"command block ({COMMAND_BLOCK_COUNT} registers) does not fit above command_address"
            )
        lo_r, hi_r = self.result_address, self.result_address + RESULT_BLOCK_COUNT
        lo_c, hi_c = self.command_address, self.command_address + COMMAND_BLOCK_COUNT
        if lo_r < hi_c and lo_c < hi_r:
            raise ValueError(
                f"result block and command block overlap in the PLC's registers (results {lo_r}..{hi_r - 1}, "
                f"{RESULT_BLOCK_COUNT} registers; commands {lo_c}..{hi_c - 1})"
            )
        if self.backoff_max_s < self.backoff_initial_s:
            raise ValueError("backoff_max_s must not be smaller than backoff_initial_s")
        return self


class ModbusSection(Section):
    """Modbus TCP to the warehouse PLC."""

    mode: Literal["server", "client", "off"] = Field("server", description="server: the PLC polls the edge")
    bind_host: str = Field("127.0.0.1", description="Address the server listens on (0.0.0.0 only on purpose)")
    port: int = Field(502, ge=0, le=65535, description="Server port (0 picks a free port, for tests)")
    allow_clients: list[str] = Field(
        default_factory=lambda: ["127.0.0.1/32", "::1/128"],
        description="Client networks allowed to connect (CIDR); anything else is dropped at accept",
    )
    write_clients: list[str] | None = Field(
        None,
        description="The PLC's address(es) (CIDR), the only clients that may write; the others only read. "
        "Unset: the single-host entries (/32, /128) of allow_clients",
    )
    max_connections: int = Field(
        4,
        ge=1,
        le=64,
        description="Concurrent client connections; when full, a newcomer evicts the idlest, and one "
        "slot stays for write_clients",
    )
    unit_id: int = Field(
        1, ge=1, le=255, description="The unit ID the server answers (1..247 or 255); others: exception 0B"
    )
    answer_unit_255: bool = Field(True, description="Also answer unit ID 255 (Modbus TCP's 'this server')")
    idle_timeout_s: float = Field(
        60.0, gt=0.0, le=3600.0, json_schema_extra=unit("s"), description="Drop a client silent this long"
    )
    word_order: WordOrder = Field("ABCD", description="32-bit word order: ABCD (high word first) or CDAB")
    heartbeat_period_s: float = Field(1.0, gt=0.0, le=60.0, json_schema_extra=unit("s"))
    max_queued_results: int = Field(
        16, ge=1, le=1024, description="Unacknowledged results held in order behind the one shown"
    )
    client: ModbusClientSection = Field(default_factory=lambda: ModbusClientSection.model_validate({}))

    @field_validator("bind_host")
    @classmethod
    def _bind_is_ip(cls, v: str) -> str:
        return _ip_literal(v, "bind_host")

    @field_validator("unit_id")
    @classmethod
    def _unit_id(cls, v: int) -> int:
        if 248 <= v <= 254:
            raise ValueError(f"unit_id {v} is reserved by Modbus; use 1..247 or 255")
        return v

    def answers_unit(self, unit_id: int) -> bool:
        """Whether the server answers a request addressed to ``unit_id``."""
        return unit_id == self.unit_id or (unit_id == 255 and self.answer_unit_255)

    @field_validator("allow_clients", "write_clients")
    @classmethod
    def _networks(cls, v: list[str] | None, info: ValidationInfo) -> list[str] | None:
        for net in v or []:
            try:
                ipaddress.ip_network(net, strict=False)
            except ValueError:
                raise ValueError(
                    f"{info.field_name} entry {net!r} is not an address or CIDR network"
                ) from None
        return v

    def writers(self) -> list[str]:
        """The clients that may write: `write_clients`, else the single hosts in `allow_clients`
        (in server mode the PLC is a client, and a /32 or /128 entry names one machine: it)."""
        if self.write_clients is not None:
            return list(self.write_clients)
        nets = [ipaddress.ip_network(n, strict=False) for n in self.allow_clients]
        return [str(n) for n in nets if n.num_addresses == 1]

    @model_validator(mode="after")
    def _writers_are_allowed(self) -> ModbusSection:
        if self.mode == "server" and self.write_clients is None and not self.writers():
            raise ValueError(
                "allow_clients names only networks, so the PLC's address is not known: set "
                'write_clients to the PLC\'s address (e.g. ["10.20.0.15/32"]); other clients only read'
            )
        allowed = [ipaddress.ip_network(n, strict=False) for n in self.allow_clients]
        for entry in self.write_clients or []:
            net = ipaddress.ip_network(entry, strict=False)
            if not any(net.version == a.version and net.subnet_of(a) for a in allowed):  # type: ignore[arg-type]
                raise ValueError(
                    f"write_clients entry {entry!r} is not within allow_clients "
                    f"({', '.join(self.allow_clients) or 'empty'}): that client could never connect"
                )
        return self


_SCRYPT_RE = re.compile(r"^scrypt\$\d+\$\d+\$\d+\$[A-Za-z0-9+/=]+\$[A-Za-z0-9+/=]+$")


class OpcUaUser(Section):
    name: str = Field(..., min_length=1, max_length=64, description="User name")
    password_hash: str = Field(..., description="From `edge opcua hash-password` (scrypt$n$r$p$salt$hash)")
    role: Literal["viewer", "operator", "admin"] = "viewer"

    @field_validator("password_hash")
    @classmethod
    def _hash_format(cls, v: str) -> str:
        if not _SCRYPT_RE.match(v):
            raise ValueError("password_hash is not a scrypt hash; make one with `edge opcua hash-password`")
        return v


class OpcUaSection(Section):
    """OPC UA server for SCADA."""

    enabled: bool = True
    bind_host: str = Field("127.0.0.1", description="Address the server listens on")
    port: int = Field(4840, ge=0, le=65535, description="Server port (0 picks a free port, for tests)")
    allow_none_policy: bool = Field(
        False, description="Offer the unencrypted None endpoint (sim on loopback)"
    )
    anonymous: Literal["none", "read"] = Field(
        "none", description="Anonymous clients: refused, or browse+read"
    )
    users: list[OpcUaUser] = Field(default_factory=list)
    trust_dir: str = Field(
        "opcua/trusted", description="Trusted client certificates, under the state directory"
    )
    auto_trust_clients: bool = Field(
        False, description="Trust every client certificate (simulated station only)"
    )
    login_max_failures: int = Field(
        5, ge=1, le=100, description="Failed logins in a row that lock the user name, and the peer host"
    )
    login_lockout_s: float = Field(
        30.0, gt=0.0, le=3600.0, json_schema_extra=unit("s"),
        description="First lockout; each further one of the same user or host doubles it",
    )  # fmt: skip
    login_lockout_max_s: float = Field(
        900.0, gt=0.0, le=86400.0, json_schema_extra=unit("s"), description="Longest lockout"
    )
    isolation: Literal["process", "thread"] = Field(
        "thread",
        description="Run the server in a process of its own (restarted if it dies), or on a thread of the "
        "station's (one interpreter: ~30 MB less memory; SCADA's load then delays the PLC's answers)",
    )
    process_nice: int = Field(
        5, ge=0, le=19, description="Added to the OPC UA process's nice value: SCADA yields to the PLC"
    )

    @field_validator("bind_host")
    @classmethod
    def _bind_is_ip(cls, v: str) -> str:
        return _ip_literal(v, "bind_host")

    @field_validator("users")
    @classmethod
    def _unique(cls, v: list[OpcUaUser]) -> list[OpcUaUser]:
        names = [u.name for u in v]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"duplicate user name(s): {', '.join(sorted(dup))}")
        return v

    @model_validator(mode="after")
    def _lockout_order(self) -> OpcUaSection:
        if self.login_lockout_max_s < self.login_lockout_s:
            raise ValueError(
                f"login_lockout_max_s ({self.login_lockout_max_s:g} s) must not be smaller than "
                f"login_lockout_s ({self.login_lockout_s:g} s)"
            )
        return self


@dataclass(frozen=True)
class FieldbusSettings:
    """The sections the fieldbus endpoints read, with the station's name and state directory (the
    OPC UA server's folder and certificates); `edge.config.fieldbus_settings` builds it."""

    modbus: ModbusSection
    opcua: OpcUaSection
    gpio: GpioSection
    station_name: str
    state_dir: Path
    journal_path: Path | None = None  # the result journal, which OPC UA HistoryRead reads
