"""The OPC UA server with a real asyncua Client over loopback."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import SecurityPolicyAes128Sha256RsaOaep, SecurityPolicyBasic256Sha256
from cryptography.x509.oid import ExtendedKeyUsageOID

from edge.fieldbus.base import BagArrived, CommandReceived, FieldbusError, FieldbusEvent, StationStatus
from edge.fieldbus.config import OpcUaSection, OpcUaUser
from edge.fieldbus.opcua_build import unece_unit_id
from edge.fieldbus.opcua_model import MODEL_URI
from edge.fieldbus.opcua_server import OpcUaServer
from edge.fieldbus.passwords import hash_password
from edge.packml import Command, State
from tests.fieldbus.helpers import QUALITY, result

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(60)]

STATION = "edge-test"
CLIENT_URI = "urn:edge:test-client"
# Cheap scrypt parameters keep the test fast; the format and the check are the production ones.
USERS = [
    OpcUaUser(name="viewer", password_hash=hash_password("view-pw", n=2**10), role="viewer"),
    OpcUaUser(name="op", password_hash=hash_password("op-pw", n=2**10), role="operator"),
    OpcUaUser(name="root", password_hash=hash_password("root-pw", n=2**10), role="admin"),
]


@pytest.fixture(scope="module")
def anyio_backend() -> str:
    return "asyncio"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Running:
    def __init__(self, server: OpcUaServer, events: list[FieldbusEvent]) -> None:
        self.server = server
        self.events = events
        self.url = server.endpoint_url


@pytest.fixture(scope="module")
async def running(tmp_path_factory: pytest.TempPathFactory) -> AsyncIterator[Running]:
    cfg = OpcUaSection(port=_free_port(), allow_none_policy=True, anonymous="read", users=USERS)
    events: list[FieldbusEvent] = []
    server = OpcUaServer(cfg, STATION, tmp_path_factory.mktemp("state"))
    await server.start(events.append)
    yield Running(server, events)
    await server.aclose()


@pytest.fixture(scope="module")
async def client_cert(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("client")
    key, cert = d / "client_key.pem", d / "client_cert.der"
    await setup_self_signed_certificate(
        key, cert, CLIENT_URI, "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "test-client"}
    )
    return key, cert


def _client(url: str, user: str | None = None, password: str | None = None) -> Client:
    c = Client(url, timeout=5)
    if user:
        c.set_user(user)
        c.set_password(password or "")
    return c


async def _station(c: Client) -> tuple[int, ua.Node]:
    ns = await c.get_namespace_index(MODEL_URI)
    machinery = await c.get_namespace_index("http://opcfoundation.org/UA/Machinery/")
    return ns, await c.nodes.objects.get_child([f"{machinery}:Machines", f"{ns}:Dimensioner"])


async def test_browse_tree_and_engineering_units(running: Running) -> None:
    async with _client(running.url) as c:
        ns, station = await _station(c)
        names = {(await n.read_browse_name()).Name for n in await station.get_children()}
        assert {"Measurement", "State", "Rig", "Statistics"} <= names
        assert {"Reset", "Start", "Stop", "Hold", "Unhold", "Suspend", "Unsuspend", "Abort", "Clear"} <= names
        assert {"Trigger", "Identification", "Alarms"} <= names
        assert (await station.read_display_name()).Text == STATION
        length = await station.get_child([f"{ns}:Measurement", f"{ns}:Length"])
        assert await length.read_data_type_as_variant_type() == ua.VariantType.Double
        eu = await (await length.get_child(["0:EngineeringUnits"])).read_value()
        assert eu.UnitId == unece_unit_id("MMT") == 5066068
        assert eu.NamespaceUri == "http://www.opcfoundation.org/UA/units/un/cefact"
        interlocks = await station.get_child([f"{ns}:State", f"{ns}:Interlocks"])
        assert {(await n.read_browse_name()).Name for n in await interlocks.get_children()} == {
            "Estop",
            "Guard",
            "MotorReady",
        }


async def test_read_published_status_and_result(running: Running) -> None:
    await running.server.show_status(
        StationStatus(state=State.EXECUTE, fault_code=0, rig_homed=True, rig_angle_deg=-60.0)
    )
    await running.server.show_result(result(3, length_mm=612.5))
    async with _client(running.url, "viewer", "view-pw") as c:
        ns, station = await _station(c)
        m = await station.get_child([f"{ns}:Measurement"])
        assert await (await m.get_child([f"{ns}:Length"])).read_value() == 612.5
        assert await (await m.get_child([f"{ns}:Sequence"])).read_value() == 3
        state = await station.get_child([f"{ns}:State"])
        assert await (await state.get_child([f"{ns}:StateCurrent"])).read_value() == 6
        assert await (await state.get_child([f"{ns}:StateName"])).read_value() == "Execute"
        rig = await station.get_child([f"{ns}:Rig"])
        assert await (await rig.get_child([f"{ns}:Angle"])).read_value() == -60.0


async def test_each_dimension_has_its_uncertainty_and_evidence_beside_it(running: Running) -> None:
    async with _client(running.url) as c:
        ns, station = await _station(c)
        m = await station.get_child([f"{ns}:Measurement"])
        names = [(await n.read_browse_name()).Name for n in await m.get_children()]
        assert names[:10] == [
            "Length", "LengthUncertainty", "LengthEvidence", "Width", "WidthUncertainty", "WidthEvidence",
            "Height", "HeightUncertainty", "HeightEvidence", "Volume",
        ]  # fmt: skip
        for dim in ("Length", "Width", "Height"):
            sigma = await m.get_child([f"{ns}:{dim}Uncertainty"])
            assert await sigma.read_data_type_as_variant_type() == ua.VariantType.Double
            eu = await (await sigma.get_child(["0:EngineeringUnits"])).read_value()
            assert (eu.UnitId, eu.DisplayName.Text) == (unece_unit_id("MMT"), "mm")
            evidence = await m.get_child([f"{ns}:{dim}Evidence"])
            assert await evidence.read_data_type_as_variant_type() == ua.VariantType.String


async def _quality_nodes(c: Client) -> dict[str, object]:
    ns, station = await _station(c)
    m = await station.get_child([f"{ns}:Measurement"])
    names = [f"{d}{kind}" for d in ("Length", "Width", "Height") for kind in ("Uncertainty", "Evidence")]
    return {n: await (await m.get_child([f"{ns}:{n}"])).read_value() for n in (*names, "Sequence")}


async def test_read_published_uncertainty_and_evidence(running: Running) -> None:
    await running.server.show_result(result(40, quality=QUALITY))
    async with _client(running.url, "viewer", "view-pw") as c:
        assert await _quality_nodes(c) == {
            "LengthUncertainty": 1.2, "LengthEvidence": "seen_face",
            "WidthUncertainty": 0.8, "WidthEvidence": "seen_face",
            "HeightUncertainty": 3.46, "HeightEvidence": "free_space",
            "Sequence": 40,
        }  # fmt: skip
    # A result without quality clears them: 0 and "" (not known), never the last bag's values.
    await running.server.show_result(result(41))
    async with _client(running.url, "viewer", "view-pw") as c:
        assert await _quality_nodes(c) == {
            "LengthUncertainty": 0.0, "LengthEvidence": "",
            "WidthUncertainty": 0.0, "WidthEvidence": "",
            "HeightUncertainty": 0.0, "HeightEvidence": "",
            "Sequence": 41,
        }  # fmt: skip


async def test_subscriber_sees_new_result_within_100_ms(running: Running) -> None:
    received: asyncio.Queue[tuple[int, float]] = asyncio.Queue()

    class Handler:
        def datachange_notification(self, node: ua.Node, val: int, data: object) -> None:
            received.put_nowait((val, time.perf_counter()))

    async with _client(running.url, "viewer", "view-pw") as c:
        ns, station = await _station(c)
        seq = await station.get_child([f"{ns}:Measurement", f"{ns}:Sequence"])
        sub = await c.create_subscription(10, Handler())
        await sub.subscribe_data_change(seq)
        await asyncio.wait_for(received.get(), 5)  # the initial value
        latencies: list[float] = []
        for n in range(100, 110):
            t0 = time.perf_counter()
            await running.server.show_result(result(n))
            while True:
                val, t1 = await asyncio.wait_for(received.get(), 5)
                if val == n:
                    break
            latencies.append((t1 - t0) * 1000)
        await sub.delete()
    latencies.sort()
    print(f"\nopcua publish→subscriber: median {latencies[5]:.1f} ms, max {latencies[-1]:.1f} ms")
    assert latencies[-1] < 100.0


async def test_methods_need_operator(running: Running) -> None:
    async with _client(running.url) as c:  # anonymous: read-only
        ns, station = await _station(c)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await station.call_method(f"{ns}:Start")
    async with _client(running.url, "viewer", "view-pw") as c:
        ns, station = await _station(c)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await station.call_method(f"{ns}:Reset")
    running.events.clear()
    async with _client(running.url, "op", "op-pw") as c:
        ns, station = await _station(c)
        assert await station.call_method(f"{ns}:Start") is True
        assert await station.call_method(f"{ns}:Abort") is True
        assert await station.call_method(f"{ns}:Trigger", ua.Variant("hmi-2", ua.VariantType.String)) is True
        with pytest.raises(ua.uaerrors.BadInvalidArgument):
            await station.call_method(f"{ns}:Trigger", ua.Variant("x" * 65, ua.VariantType.String))
        with pytest.raises(ua.uaerrors.BadInvalidArgument):
            await station.call_method(f"{ns}:Trigger", ua.Variant(7, ua.VariantType.Int32))
    assert running.events == [
        CommandReceived(Command.START, "opcua"),
        CommandReceived(Command.ABORT, "opcua"),
        BagArrived("opcua:hmi-2"),
    ]


async def test_every_packml_command_is_a_method_reaching_the_controller_as_modbus_commands_do(
    running: Running,
) -> None:
    running.events.clear()
    async with _client(running.url, "op", "op-pw") as c:
        ns, station = await _station(c)
        for cmd in Command:  # PackTags CntrlCmd 1 Reset ... 9 Clear
            method = await station.get_child([f"{ns}:{cmd.name.title()}"])
            assert method.nodeid == ua.NodeId(cmd.name.title(), ns)
            assert await station.call_method(method) is True
    assert running.events == [CommandReceived(cmd, "opcua") for cmd in sorted(Command)]
    running.events.clear()
    async with _client(running.url, "viewer", "view-pw") as c:
        ns, station = await _station(c)
        for name in ("Hold", "Suspend", "Unhold", "Unsuspend"):
            with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                await station.call_method(f"{ns}:{name}")
    assert running.events == [], "a refused call reaches nothing"


async def test_nobody_writes_measurement_nodes(running: Running) -> None:
    for user, pw in ((None, None), ("op", "op-pw"), ("root", "root-pw")):
        async with _client(running.url, user, pw) as c:
            ns, station = await _station(c)
            length = await station.get_child([f"{ns}:Measurement", f"{ns}:Length"])
            with pytest.raises((ua.uaerrors.BadUserAccessDenied, ua.uaerrors.BadNotWritable)):
                await length.write_value(ua.DataValue(ua.Variant(1.0, ua.VariantType.Double)))
            sigma = await station.get_child([f"{ns}:Measurement", f"{ns}:LengthUncertainty"])
            with pytest.raises((ua.uaerrors.BadUserAccessDenied, ua.uaerrors.BadNotWritable)):
                await sigma.write_value(ua.DataValue(ua.Variant(0.1, ua.VariantType.Double)))
            evidence = await station.get_child([f"{ns}:Measurement", f"{ns}:LengthEvidence"])
            with pytest.raises((ua.uaerrors.BadUserAccessDenied, ua.uaerrors.BadNotWritable)):
                await evidence.write_value(ua.DataValue(ua.Variant("seen_face", ua.VariantType.String)))


async def test_wrong_password_and_admin_by_name_are_refused(running: Running) -> None:
    for user, pw in (("op", "wrong"), ("admin", ""), ("Admin", "admin"), ("nobody", "x")):
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            async with _client(running.url, user, pw):
                pass


@pytest.mark.parametrize(
    ("policy", "mode"),
    [
        (SecurityPolicyBasic256Sha256, ua.MessageSecurityMode.SignAndEncrypt),
        (SecurityPolicyBasic256Sha256, ua.MessageSecurityMode.Sign),
        (SecurityPolicyAes128Sha256RsaOaep, ua.MessageSecurityMode.SignAndEncrypt),
    ],
    ids=["basic256sha256-encrypt", "basic256sha256-sign", "aes128-encrypt"],
)
async def test_secure_session_with_trusted_client_certificate(
    running: Running, client_cert: tuple[Path, Path], policy: type, mode: ua.MessageSecurityMode
) -> None:
    key, cert = client_cert
    trusted = running.server.trust_dir / cert.name
    trusted.unlink(missing_ok=True)

    async def connect() -> float:
        c = _client(running.url, "op", "op-pw")
        c.application_uri = CLIENT_URI
        await c.set_security(policy, str(cert), str(key), mode=mode)
        async with c:
            ns, station = await _station(c)
            value: float = await (await station.get_child([f"{ns}:Measurement", f"{ns}:Length"])).read_value()
            return value

    with pytest.raises(ua.uaerrors.BadCertificateUntrusted):
        await connect()
    trusted.write_bytes(cert.read_bytes())
    assert isinstance(await connect(), float)


async def test_locked_down_server_offers_no_none_policy_and_no_anonymous(
    tmp_path: Path, client_cert: tuple[Path, Path]
) -> None:
    cfg = OpcUaSection(port=_free_port(), users=USERS)
    server = OpcUaServer(cfg, STATION, tmp_path)
    await server.start(lambda e: None)
    try:
        assert server.cert_path.exists(), "certificate generated on first start"
        assert server.key_path.stat().st_mode & 0o077 == 0, "private key readable by its owner only"
        async with Client(server.endpoint_url, timeout=5):
            pass
    except ua.UaError as exc:
        refused: Exception | None = exc
    else:
        refused = None
    try:
        assert refused is not None, "an anonymous None-policy connection must be refused"
        c = Client(server.endpoint_url, timeout=5)
        endpoints = await c.connect_and_get_server_endpoints()
        uris = {e.SecurityPolicyUri.rsplit("#", 1)[1] for e in endpoints}
        assert uris == {"Basic256Sha256", "Aes128_Sha256_RsaOaep"}
        modes = {(e.SecurityPolicyUri.rsplit("#", 1)[1], e.SecurityMode) for e in endpoints}
        assert ("Basic256Sha256", ua.MessageSecurityMode.Sign) in modes
        assert ("Basic256Sha256", ua.MessageSecurityMode.SignAndEncrypt) in modes
        for e in endpoints:
            assert {t.TokenType for t in e.UserIdentityTokens} == {ua.UserTokenType.UserName}
        first_cert = server.cert_path.read_bytes()
    finally:
        await server.aclose()
    again = OpcUaServer(cfg, STATION, tmp_path)
    await again.start(lambda e: None)
    try:
        assert again.cert_path.read_bytes() == first_cert, "certificate kept across restarts"
    finally:
        await again.aclose()


def test_auto_trust_only_in_sim(tmp_path: Path) -> None:
    cfg = OpcUaSection(auto_trust_clients=True)
    with pytest.raises(FieldbusError, match="auto_trust_clients is allowed only on the simulated station"):
        OpcUaServer(cfg, STATION, tmp_path)
    assert OpcUaServer(cfg, STATION, tmp_path, sim=True).sim


def test_user_manager_checks_password_role_and_channel_certificate() -> None:
    from asyncua.crypto.permission_rules import UserRole

    from edge.fieldbus.opcua_server import StationUser, StationUserManager

    trusted = {b"good-der"}
    cfg = OpcUaSection(users=USERS, anonymous="none")
    um = StationUserManager(cfg, lambda der: der in trusted)
    user = um.get_user(None, "root", "root-pw", certificate=b"good-der")
    assert isinstance(user, StationUser) and user.station_role == "admin"
    assert user.role is UserRole.User, "never asyncua's Admin, which bypasses node access levels"
    assert um.get_user(None, "root", "root-pw", certificate=b"other-der") is None
    assert um.get_user(None, "root", "wrong") is None
    assert um.get_user(None, None, None) is None, "anonymous off"
    anon = StationUserManager(OpcUaSection(anonymous="read"), lambda der: False)
    viewer = anon.get_user(None, None, None)
    assert isinstance(viewer, StationUser) and viewer.station_role == "viewer"


async def test_a_status_refresh_writes_only_the_nodes_that_changed(
    running: Running, monkeypatch: pytest.MonkeyPatch
) -> None:
    server = running.server
    status = StationStatus(state=State.EXECUTE, rig_homed=True, rig_angle_deg=10.0)
    await server.show_status(status)
    written: list[str] = []
    real_write = server._write

    async def counting(key: str, value: object, vtype: ua.VariantType) -> None:
        written.append(key)
        await real_write(key, value, vtype)

    monkeypatch.setattr(server, "_write", counting)
    await server.show_status(status)
    assert written == [], "an unchanged status writes nothing"
    await server.show_status(StationStatus(state=State.EXECUTE, rig_homed=True, rig_angle_deg=-12.5))
    assert written == ["Rig.Angle"], "the rail moved: only its angle is written"
    async with _client(running.url) as c:
        ns, station = await _station(c)
        rig = await station.get_child([f"{ns}:Rig"])
        assert await (await rig.get_child([f"{ns}:Angle"])).read_value() == -12.5
        assert await (await rig.get_child([f"{ns}:Homed"])).read_value() is True


async def test_the_server_key_is_made_off_the_event_loop_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import threading

    import edge.fieldbus.opcua_server as mod

    threads: list[int] = []
    real = mod.setup_self_signed_certificate

    async def noting(*args: object) -> None:
        threads.append(threading.get_ident())
        await real(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(mod, "setup_self_signed_certificate", noting)
    server = OpcUaServer(OpcUaSection(port=_free_port(), allow_none_policy=True), STATION, tmp_path)
    await server.start(lambda e: None)
    try:
        assert server.key_path.exists() and server.key_path.stat().st_mode & 0o077 == 0
        assert threads and threading.get_ident() not in threads, "the RSA key was made on the loop"
    finally:
        await server.aclose()


async def _statistics(url: str) -> dict[str, int]:
    async with _client(url, "viewer", "view-pw") as c:
        ns, station = await _station(c)
        stats = await station.get_child([f"{ns}:Statistics"])
        return {
            name: await (await stats.get_child([f"{ns}:{name}"])).read_value()
            for name in ("BagsMeasured", "BagsRejected", "BagsFailed")
        }


async def test_the_statistics_are_restored_to_the_stations_counts_and_a_bad_count_is_refused(
    running: Running,
) -> None:
    from edge.results import ResultStatus

    counts = {ResultStatus.OK: 7, ResultStatus.REJECTED: 2, ResultStatus.FAILED: 1}
    await running.server.restore_counts(counts)
    assert await _statistics(running.url) == {"BagsMeasured": 7, "BagsRejected": 2, "BagsFailed": 1}
    await running.server.show_result(result(50))  # and counting goes on from there
    assert await _statistics(running.url) == {"BagsMeasured": 8, "BagsRejected": 2, "BagsFailed": 1}
    for bad in (-1, 2.5, True):
        with pytest.raises(
            FieldbusError, match=f"^opcua: a count of OK results must be a whole number >= 0, got {bad!r}$"
        ):
            await running.server.restore_counts({ResultStatus.OK: bad, ResultStatus.FAILED: 0})  # type: ignore[dict-item]
    assert await _statistics(running.url) == {
        "BagsMeasured": 8,
        "BagsRejected": 2,
        "BagsFailed": 1,
    }  # unchanged
