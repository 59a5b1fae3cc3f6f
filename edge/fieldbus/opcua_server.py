"""OPC UA server for SCADA (asyncua 2.1), with asyncua's permissive defaults replaced.

asyncua out of the box offers a None endpoint, lets anyone in, and makes any user called "admin" an
administrator.  Here: only the Basic256Sha256 (Sign, SignAndEncrypt) and Aes128_Sha256_RsaOaep
endpoints unless the None policy is configured; users come from config with scrypt hashes and one of
three roles; anonymous may browse and read or nothing at all; methods need an operator; no
variable is writable by anybody; client certificates must be in the trust folder (auto-trust only on
the simulated station).
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from asyncua import Node, Server, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.permission_rules import SimpleRoleRuleset, User
from cryptography.x509.oid import ExtendedKeyUsageOID

from edge import __version__
from edge.fieldbus.base import (
    INTERLOCK_NAMES,
    BagArrived,
    CommandReceived,
    EventSink,
    FieldbusError,
    Result,
    StationStatus,
)
from edge.fieldbus.config import OpcUaSection
from edge.fieldbus.opcua_alarms import FaultAlarms
from edge.fieldbus.opcua_aspace import standard_address_space
from edge.fieldbus.opcua_build import build_model, nid, ua_time
from edge.fieldbus.opcua_history import JournalHistory
from edge.fieldbus.opcua_model import (
    MANUFACTURER,
    MODEL_URI,
    PRODUCT_NAME,
    PRODUCT_URI,
    camel,
    permissive_key,
)
from edge.fieldbus.opcua_nodesets import COMPANIONS, CompanionError, nodeset_text, register_companions
from edge.fieldbus.opcua_trust import AutoTrustValidator, TrustFolderValidator
from edge.fieldbus.opcua_users import Role, StationUser, StationUserManager, install_activate_hook
from edge.log import get_logger
from edge.packml import Command
from edge.results import DIMENSIONS, ResultStatus
from edge.safety.interlock import Permissive

log = get_logger("fieldbus.opcua")

# The Statistics counter each result status adds to (NONE, "nothing shown", is never a bag's status).
STATISTICS = {ResultStatus.OK: "measured", ResultStatus.REJECTED: "rejected", ResultStatus.FAILED: "failed"}

_ACCEPTED = ua.Argument(
    Name="Accepted",
    DataType=nid(ua.ObjectIds.Boolean),
    ValueRank=-1,
    Description=ua.LocalizedText("True when the station took the command into its queue"),
)


# --- users and permissions --------------------------------------------------------------------------


def _ids(*names: str) -> frozenset[ua.NodeId]:
    return frozenset(nid(getattr(ua.ObjectIds, f"{n}Request_Encoding_DefaultBinary")) for n in names)


_READ = _ids(
    "CreateSession", "CloseSession", "ActivateSession", "Read", "Browse", "BrowseNext", "GetEndpoints",
    "FindServers", "TranslateBrowsePathsToNodeIds", "CreateSubscription", "ModifySubscription",
    "DeleteSubscriptions", "TransferSubscriptions", "CreateMonitoredItems", "ModifyMonitoredItems",
    "DeleteMonitoredItems", "SetMonitoringMode", "SetPublishingMode", "Publish", "Republish",
    "CloseSecureChannel", "RegisterNodes", "UnregisterNodes", "HistoryRead",
)  # fmt: skip
_CALL = _ids("Call")

#: What each role may ask for.  Nobody writes attributes, adds or deletes nodes remotely: every value
#: the server shows is the station's to set.  Admin has the operator's rights today; it exists so
#: configuration methods can be added for it without re-issuing user lists.
ROLE_SERVICES: dict[Role, frozenset[ua.NodeId]] = {
    "viewer": _READ,
    "operator": _READ | _CALL,
    "admin": _READ | _CALL,
}


class RoleRuleset(SimpleRoleRuleset):
    """Role-based permissions by our roles (replaces asyncua's admin/user/anonymous table)."""

    def check_validity(self, user: User | None, action_type_id: ua.NodeId, body: Any) -> bool:
        if not isinstance(user, StationUser):
            return False
        role = user.station_role
        allowed = action_type_id in ROLE_SERVICES[role]
        if not allowed:
            log.warning("opcua_request_refused", user=user.name or "(anonymous)", role=role)
        return allowed


# --- the server -------------------------------------------------------------------------------------


class OpcUaServer:
    """A `FieldbusEndpoint` publishing the station to SCADA."""

    name = "opcua"

    def __init__(
        self,
        cfg: OpcUaSection,
        station_name: str,
        state_dir: Path,
        *,
        sim: bool = False,
        journal_path: Path | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if cfg.auto_trust_clients and not sim:
            raise FieldbusError("opcua.auto_trust_clients is allowed only on the simulated station (--sim)")
        self.cfg = cfg
        self.station_name = station_name
        self.state_dir = Path(state_dir)
        self.sim = sim
        self.journal_path = journal_path  # HistoryRead reads it (read-only); None: no history
        self.app_uri = f"urn:edge:{station_name}"
        self.endpoint_url = f"opc.tcp://{cfg.bind_host}:{cfg.port}/edge/"
        self._server: Server | None = None
        self._sink: EventSink | None = None
        self._nodes: dict[str, Node] = {}
        self._alarms: FaultAlarms | None = None
        self._status_shown: dict[str, Any] = {}  # what `show_status` last wrote to each node
        self._counts = {"measured": 0, "rejected": 0, "failed": 0}
        self._users: StationUserManager | None = None
        self._clock = clock  # the login lockout's clock

    @property
    def cert_path(self) -> Path:
        return self.state_dir / "opcua" / "server_cert.der"

    @property
    def key_path(self) -> Path:
        return self.state_dir / "opcua" / "server_key.pem"

    @property
    def trust_dir(self) -> Path:
        return self.state_dir / self.cfg.trust_dir

    def __repr__(self) -> str:
        return f"<OpcUaServer {self.endpoint_url} {'running' if self._server else 'stopped'}>"

    async def start(self, sink: EventSink) -> None:
        self._sink = sink
        try:
            await self._start()
        except FieldbusError:
            raise
        except (OSError, ua.UaError, CompanionError) as exc:
            await self.aclose()
            raise FieldbusError(f"OPC UA server cannot start on {self.endpoint_url}: {exc}") from exc

    async def _start(self) -> None:
        self.cert_path.parent.mkdir(parents=True, exist_ok=True)
        self.trust_dir.mkdir(parents=True, exist_ok=True)
        first = not self.cert_path.exists()
        # Making the RSA key takes a second of CPU on a Pi: in a thread, as Modbus already answers.
        await asyncio.to_thread(asyncio.run, self._certificate())
        self.key_path.chmod(0o600)  # asyncua writes it with the process umask
        if first:
            log.info("opcua_certificate_generated", path=str(self.cert_path))

        validator: TrustFolderValidator | AutoTrustValidator = (
            AutoTrustValidator(self.trust_dir)
            if self.cfg.auto_trust_clients
            else TrustFolderValidator(self.trust_dir)
        )
        shelf = await standard_address_space(self.cert_path.parent)  # read node by node, not built
        install_activate_hook()  # password checks off the loop (raises if asyncua is not the checked one)
        users = self._users = StationUserManager(self.cfg, validator.is_trusted, clock=self._clock)
        server = Server(user_manager=users)
        server.iserver.bind_condition_methods = True  # ConditionRefresh replays the active alarms
        await server.init(shelf)
        await server.set_build_info(
            PRODUCT_URI, MANUFACTURER, PRODUCT_NAME, __version__, __version__, datetime.now(UTC)
        )
        server.allow_remote_admin(False)
        server.set_endpoint(self.endpoint_url)
        server.set_server_name(f"edge {self.station_name}")
        await server.set_application_uri(self.app_uri)
        await server.load_certificate(str(self.cert_path))
        await server.load_private_key(str(self.key_path))
        policies = [
            ua.SecurityPolicyType.Basic256Sha256_Sign,
            ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
            ua.SecurityPolicyType.Aes128Sha256RsaOaep_SignAndEncrypt,
        ]
        if self.cfg.allow_none_policy:
            policies.insert(0, ua.SecurityPolicyType.NoSecurity)
        server.set_security_policy(policies, permission_ruleset=RoleRuleset())
        tokens: list[type] = [ua.UserNameIdentityToken]
        if self.cfg.anonymous == "read":
            tokens.append(ua.AnonymousIdentityToken)
        server.set_identity_tokens(tokens)
        server.set_certificate_validator(validator)
        self._status_shown.clear()
        await self._build_tree(server, from_shelf=shelf is not None)
        await server.start()
        self._server = server
        log.info("opcua_server_listening", url=self.endpoint_url, none_policy=self.cfg.allow_none_policy)
        if not self.cfg.users and self.cfg.anonymous == "none":
            log.warning("opcua_nobody_can_log_in", why="no [[opcua.users]] and anonymous = none")

    async def _certificate(self) -> None:
        await setup_self_signed_certificate(
            self.key_path,
            self.cert_path,
            self.app_uri,
            socket.gethostname(),
            [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH],
            {"organizationName": "edge", "commonName": self.station_name},
        )

    async def _build_tree(self, server: Server, *, from_shelf: bool) -> None:
        if from_shelf:
            await register_companions(server)  # their nodes are in the shelf
        else:  # the degraded path: imported here, on the loop (~1 s), as the standard nodes were built
            for companion in COMPANIONS:
                await server.import_xml(xmlstring=nodeset_text(companion))
        self.ns = await server.register_namespace(MODEL_URI)
        identification = {
            "Manufacturer": MANUFACTURER,
            "Model": PRODUCT_NAME,
            "ProductCode": "edge-bagdim",
            "SerialNumber": self.station_name,
            "SoftwareRevision": __version__,
            "ProductInstanceUri": self.app_uri,
        }
        built = await build_model(server, self.ns, self.station_name, identification, self._method_for)
        self._nodes = built.nodes
        self._alarms = await FaultAlarms.create(server, built.root, instance_ns=1)
        if self.journal_path is not None:
            history = JournalHistory(self.journal_path, self.ns)
            server.iserver.history_manager.set_storage(history)

    def _method_for(self, key: str) -> tuple[Any, list[ua.Argument], list[ua.Argument]]:
        """The callback and arguments of the model's method ``key``."""
        if key == "Trigger":
            source = ua.Argument(
                Name="Source",
                DataType=nid(ua.ObjectIds.String),
                ValueRank=-1,
                Description=ua.LocalizedText("Who reports the bag (free text for the log, e.g. 'scada-hmi')"),
            )
            return self._trigger, [source], [_ACCEPTED]
        return self._command_method(Command[key.upper()]), [], [_ACCEPTED]

    def _emit(self, event: CommandReceived | BagArrived) -> None:
        if self._sink is not None:
            self._sink(event)

    def _command_method(self, cmd: Command) -> Any:
        async def call(parent: ua.NodeId) -> list[ua.Variant]:
            self._emit(CommandReceived(cmd, "opcua"))
            log.info("opcua_command", command=cmd.name)
            return [ua.Variant(True, ua.VariantType.Boolean)]

        return call

    async def _trigger(self, parent: ua.NodeId, source: ua.Variant) -> list[ua.Variant] | ua.CallMethodResult:
        text = source.Value
        if not isinstance(text, str) or len(text) > 64:
            # Per Part 4 Call: the call fails as a whole, and the argument says why.
            log.warning("opcua_trigger_refused", why="Source must be a string of at most 64 characters")
            return ua.CallMethodResult(
                StatusCode=ua.StatusCode(ua.UInt32(ua.StatusCodes.BadInvalidArgument)),
                InputArgumentResults=[ua.StatusCode(ua.UInt32(ua.StatusCodes.BadOutOfRange))],
            )
        self._emit(BagArrived(f"opcua:{text}" if text else "opcua"))
        return [ua.Variant(True, ua.VariantType.Boolean)]

    async def _write(self, key: str, value: Any, vtype: ua.VariantType, at: datetime | None = None) -> None:
        """Write a value with its SourceTimestamp (``at``: when it was measured; default now)."""
        now = datetime.now(UTC)
        dv = ua.DataValue(
            ua.Variant(value, vtype), SourceTimestamp=ua_time(at or now), ServerTimestamp=ua_time(now)
        )
        await self._nodes[key].write_value(dv)

    def session_count(self) -> int:
        return session_count()

    def child_info(self) -> dict[str, Any]:
        """What `edge.fieldbus.process.ProcessEndpoint` reports of the server in its own process."""
        return {"endpoint_url": self.endpoint_url, "sessions": session_count()}

    async def show_result(self, result: Result) -> None:
        if self._server is None:
            return
        d, at = ua.VariantType.Double, result.timestamp  # SourceTimestamp: when the bag was measured
        # Sequence last: a subscriber keyed on it sees a complete result.
        await self._write("Measurement.Length", result.length_mm, d, at)
        await self._write("Measurement.Width", result.width_mm, d, at)
        await self._write("Measurement.Height", result.height_mm, d, at)
        await self._write("Measurement.Volume", result.volume_l, d, at)
        # Not known: 0 with evidence "" (as the Modbus registers carry it: 0 and code 0).
        known = dict(result.quality) if result.quality is not None else {}
        for dim in DIMENSIONS:
            q = known.get(dim)
            await self._write(f"Measurement.{dim.title()}Uncertainty", q.uncertainty_mm if q else 0.0, d, at)
            evidence = q.evidence.slug if q else ""
            await self._write(f"Measurement.{dim.title()}Evidence", evidence, ua.VariantType.String, at)
        await self._write("Measurement.Status", result.status.code, ua.VariantType.UInt32, at)
        await self._write("Measurement.ReasonCode", int(result.reason), ua.VariantType.UInt32, at)
        await self._write("Measurement.Timestamp", result.timestamp, ua.VariantType.DateTime, at)
        # The PLC's own ID for the bag (0: none sent), and whether NTP had set the clock at Timestamp
        # (not known, for a result journalled by an older release: shown as not synced).
        await self._write("Measurement.TrackingId", result.tracking_id, ua.VariantType.UInt32, at)
        await self._write("Measurement.ClockSynced", bool(result.clock_synced), ua.VariantType.Boolean, at)
        if result.status in STATISTICS:
            self._counts[STATISTICS[result.status]] += 1
        await self._write_counts(at)
        await self._write("Statistics.LastCycleTime", float(result.cycle_time_ms), d, at)
        await self._write("Measurement.Sequence", result.sequence, ua.VariantType.UInt32, at)

    async def restore_counts(self, by_status: dict[ResultStatus, int]) -> None:
        """Set the Statistics counters to the station's own counts of the results it has shown, by
        status (a server in a process of its own that was replaced: its successor goes on counting
        from the station's figures, not from zero)."""
        counts = {key: 0 for key in self._counts}
        for status, n in by_status.items():
            if status not in STATISTICS:
                continue
            if isinstance(n, bool) or not isinstance(n, int) or n < 0:
                raise FieldbusError(
                    f"opcua: a count of {status.name} results must be a whole number >= 0, got {n!r}"
                )
            counts[STATISTICS[status]] = n
        self._counts = counts
        if self._server is not None:
            await self._write_counts(None)

    async def _write_counts(self, at: datetime | None) -> None:
        u32 = ua.VariantType.UInt32
        await self._write("Statistics.BagsMeasured", self._counts["measured"], u32, at)
        await self._write("Statistics.BagsRejected", self._counts["rejected"], u32, at)
        await self._write("Statistics.BagsFailed", self._counts["failed"], u32, at)

    async def show_status(self, status: StationStatus) -> None:
        """Write the status nodes whose value changed: while the rail moves, every refresh
        (``status_period_s``) changes the angle alone, and each write is asyncua's work on the loop.
        A fault that latches or clears raises or clears its alarm."""
        if self._server is None:
            return
        for key, value, vtype in _status_values(status):
            if key not in self._status_shown or self._status_shown[key] != value:
                await self._write(key, value, vtype)
                self._status_shown[key] = value
        if self._alarms is not None:
            await self._alarms.show_fault(status.fault_code, status.fault_text)

    async def aclose(self) -> None:
        server, self._server = self._server, None
        users, self._users = self._users, None
        if users is not None:
            users.close()
        if server is not None:
            try:
                await asyncio.shield(server.stop())
            except Exception as exc:
                raise FieldbusError(f"OPC UA server did not stop cleanly: {exc}") from exc
            log.info("opcua_server_closed", url=self.endpoint_url)


def session_count() -> int:
    """Open OPC UA sessions in this process (asyncua counts them on its session class; 0 if the
    attribute is not there in another asyncua)."""
    from asyncua.server.internal_session import InternalSession

    return int(getattr(InternalSession, "_current_connections", 0))


def _status_values(status: StationStatus) -> list[tuple[str, Any, ua.VariantType]]:
    """What `show_status` shows: (model key, value, variant type)."""
    i32, text, on = ua.VariantType.Int32, ua.VariantType.String, ua.VariantType.Boolean
    return [
        ("State.StateCurrent", int(status.state), i32),
        ("State.StateName", status.state.name.title(), text),
        ("State.UnitMode", int(status.unit_mode), i32),
        ("State.FaultCode", status.fault_code, ua.VariantType.UInt16),
        ("State.FaultText", status.fault_text, text),
        *(
            (f"State.Interlocks.{camel(n)}", bool(status.interlocks.get(n, False)), on)
            for n in INTERLOCK_NAMES
        ),
        *((permissive_key(p), bool(status.permissives.get(p.value, False)), on) for p in Permissive),
        ("Rig.Angle", status.rig_angle_deg, ua.VariantType.Double),
        ("Rig.Homed", status.rig_homed, on),
        ("Fleet.SparkplugState", status.sparkplug_state, text),
        ("Fleet.Backlog", status.sparkplug_backlog, ua.VariantType.UInt32),
    ]
